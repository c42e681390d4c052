"""The ``marl-lookahead`` console script (also ``python -m marl_lookahead``).

Subcommands:
  envs   table of registered env ids with their agents, spaces and model-twin support
  train  train one or several seeds into runs/NAME/seed-S/ (resumable)
  sweep  a grid of envs x algos x seeds x settings on Ray Tune or local processes (resumable)
  eval   evaluate a run's newest checkpoint, optionally recording a video
  plot   learning curves of run groups (mean and standard error over seeds)
  demo   the README's main job
User errors (unknown ids, bad values, filesystem errors) exit with status 2 and a one-line message, never
a traceback; so does a missing optional package (the line names it and its install command) or an
installed one whose version or API is not supported (the line names the installed version and the
supported range). A failed run (an env copy that raised, hung or returned NaN/inf; a non-finite loss)
exits with 1. SIGINT/SIGTERM during ``train`` writes a checkpoint and exits with 128 + the signal number,
saying how to resume (:mod:`marl_lookahead.cli_errors`; ``--debug`` adds the traceback).

Opening a run folder (``eval``, ``train --resume``, ``sweep --resume``) executes no code from it;
folders of older versions need ``--trust-pickle`` (docs/security.md). The seed of ``train`` is, first
to last: ``--seeds`` / ``--seed``, ``--set seed=``, the ``--config`` file's ``seed``, 0.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


class UserError(ValueError):
    """A bad command-line argument: printed as one line, exit status 2."""


def _space_shape(space) -> str:
    if hasattr(space, "n"):
        return f"Discrete({space.n})"
    return "x".join(str(d) for d in space.shape) or "()"


def cmd_envs(args: argparse.Namespace) -> int:
    import marl_lookahead as ml
    from marl_lookahead.optional import MissingPackageError

    ids = ml.list_envs(args.namespace) if args.namespace else ml.list_envs()
    if not ids:
        raise UserError(
            f"no env ids under namespace {args.namespace!r}; namespaces: "
            f"{sorted({i.split('/')[0] for i in ml.list_envs()})}"
        )
    header = f"{'env id':<44} {'agents':>6}  {'obs':<28} {'actions':<22} {'state':>5}  term  obs_idx"
    print(header)
    print("-" * len(header))
    for env_id in ids:
        try:
            env = ml.make(env_id)
        except MissingPackageError as error:  # an optional benchmark (GRF, SMAX) that is not installed
            print(f"{env_id:<44} not installed: {error}")
            continue
        except ImportError as error:  # installed, but a version or API we do not support
            print(f"{env_id:<44} unusable: {error}")
            continue
        agents = env.possible_agents
        obs = ",".join(_space_shape(env.observation_space(a)) for a in agents)
        act = ",".join(_space_shape(env.action_space(a)) for a in agents)
        term = "yes" if hasattr(env, "is_terminal") else "no"
        exact = "yes" if _has_obs_indices(env) else "no"
        print(
            f"{env_id:<44} {len(agents):>6}  {obs[:28]:<28} {act[:22]:<22} "
            f"{env.state_space.shape[0]:>5}  {term:<4}  {exact}"
        )
        env.close()
    return 0


def _has_obs_indices(env) -> bool:
    obs_indices = getattr(env, "obs_indices", None)
    if obs_indices is None:
        return False
    try:
        return all(obs_indices(agent) is not None for agent in env.possible_agents)
    except (ValueError, NotImplementedError):
        return False


def cmd_demo(args: argparse.Namespace) -> int:
    """The README's main job: the paper's Figure 3 and a short HalfCheetah 2x3 comparison."""
    from marl_lookahead.demo import run_demo

    run_demo(args.out, quick=args.quick)
    return 0


def _seeds(args: argparse.Namespace, config: dict) -> list[int]:
    """``--seeds``, else ``--seed``, else the config's ``seed`` (from ``--set seed=`` or the config file), else 0."""
    if args.seeds is None:
        seed = args.seed if args.seed is not None else config.get("seed")
        return [0 if seed is None else seed]
    try:
        return [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise UserError(f"--seeds takes comma-separated integers like 0,1,2, got {args.seeds!r}") from None


def _train_config(args: argparse.Namespace) -> dict:
    """The run config: the preset, then the ``--config`` file, then the command line's ENV_ID,
    ``--algo``, ``--steps``, ``--n-envs``, ``--lookahead`` and ``--set`` (later ones win)."""
    import marl_lookahead as ml
    from marl_lookahead import runs

    file_config = runs.load_file(args.config) if args.config else {}
    env = args.env or file_config.get("env")
    if env is None:
        raise UserError("give an ENV_ID (see `marl-lookahead envs`), a config with `env:`, or --resume RUN_DIR")
    ml.spec(env)  # unknown ids fail here with the close matches
    config: dict = {}
    if args.preset is not None:
        config.update(runs.preset_config(env, args.algo or file_config.get("algo") or "happo", args.preset))
    config = {**config, **file_config}
    config["env"] = env
    for key, value in (("algo", args.algo), ("steps", args.steps), ("n_envs", args.n_envs), ("threads", args.threads)):
        if value is not None:
            config[key] = value
    if args.lookahead:  # with a preset, the lookahead settings of the same regime, written out
        config["lookahead"] = True if args.preset is None else runs.preset_lookahead(env, args.preset)
    config.setdefault("steps", 100_000)
    config.setdefault("checkpoint_every", 0)
    config.setdefault("keep_checkpoints", runs.DEFAULT_KEEP)
    for assignment in args.set or []:
        runs.apply_set(config, assignment)
    return runs.validate(config)


def cmd_train(args: argparse.Namespace) -> int:
    from marl_lookahead import runs

    if args.resume:
        result = runs.train_run(
            {}, args.resume, resume=True, trust_pickle=args.trust_pickle, progress_bar=not args.no_progress
        )
        _print_result(result)
        return 0
    base = _train_config(args)
    if not args.out:
        raise UserError("train needs --out runs/NAME (or --resume runs/NAME/seed-S)")
    if args.threads is not None and args.threads < 1:
        raise UserError(f"--threads must be a positive integer, got {args.threads}")
    base.setdefault("threads", 1)
    jobs = [(runs.validate({**base, "seed": seed}), f"{args.out}/seed-{seed}") for seed in _seeds(args, base)]
    parallel = args.workers > 1 and len(jobs) > 1
    _set_threads(base["threads"], args.workers if parallel else 1)
    if parallel:
        return _train_in_workers(jobs, args.workers, base["threads"], args.overwrite)
    for k, (cfg, out) in enumerate(jobs):
        try:
            _print_result(
                runs.train_run(cfg, out, overwrite=args.overwrite, progress_bar=not args.no_progress), cfg["steps"]
            )
        except runs.TrainingInterrupted:
            if jobs[k + 1 :]:
                print(f"not started: {', '.join(out for _, out in jobs[k + 1 :])}", file=sys.stderr)
            raise
    return 0


def _set_threads(threads: int | None, processes: int) -> None:
    """This process's torch intra-op threads (the CLI's own process: not a library user's) and one line
    saying what each training process uses."""
    import torch

    if threads is not None:
        torch.set_num_threads(threads)
    chosen = f"{threads}" if threads is not None else f"torch's default ({torch.get_num_threads()})"
    where = f"each of {processes} worker processes" if processes > 1 else "this process"
    print(f"torch intra-op threads: {chosen} in {where} (--threads to change)")


def _train_in_workers(jobs: list[tuple[dict, str]], workers: int, threads: int | None, overwrite: bool = False) -> int:
    """Seeds in the sweep engine's process pool; a stop signal here is passed on to them as SIGTERM."""
    from marl_lookahead import runs
    from marl_lookahead.sweep import process_pool

    with process_pool(workers, threads) as pool:
        futures = [
            pool.submit(runs.train_run, cfg, out, overwrite=overwrite, progress_bar=False, echo=print)
            for cfg, out in jobs
        ]
        status = 0
        for future, (cfg, _) in zip(futures, jobs):
            try:
                _print_result(future.result(), cfg["steps"])
            except runs.TrainingInterrupted as stopped:
                print(f"marl-lookahead train: {stopped}", file=sys.stderr)
                status = 128 + stopped.signum
    return status


def _print_result(result: dict, requested: int | None = None) -> None:
    """One line per finished run; says so when whole iterations ran past the ``requested`` steps."""
    evaluation = result["evaluation"]
    rounded = (
        f" ({requested} requested, rounded up to whole iterations of n_envs x n_steps env steps)"
        if requested is not None and result["steps"] != requested
        else ""
    )
    print(
        f"{result['run_dir']}: {result['steps']} steps{rounded}, evaluation return "
        f"{evaluation['mean_return']:.2f} +- {evaluation['std_return']:.2f} "
        f"over {len(evaluation['returns'])} episodes"
    )


def cmd_sweep(args: argparse.Namespace) -> int:
    from marl_lookahead import sweep

    if (args.spec is None) == (args.resume is None):
        raise UserError("sweep takes a SPEC.yaml or --resume SWEEP_DIR (one of them)")
    if args.resume is not None:
        if not Path(args.resume).is_dir():
            raise UserError(f"sweep dir {args.resume} does not exist")
        spec = sweep.load_spec(Path(args.resume) / sweep.SPEC_FILE)
    else:
        spec = sweep.load_spec(args.spec)
    for key in ("backend", "address"):
        if getattr(args, key) is not None:
            spec[key] = getattr(args, key)
    try:
        sweep.sweep(spec, resume=args.resume is not None, trust_pickle=args.trust_pickle)
    except sweep.SweepError as error:
        print(f"marl-lookahead sweep: {error}", file=sys.stderr)
        return 1
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    import marl_lookahead as ml
    from marl_lookahead import runs

    if not Path(args.run_dir).exists():
        raise UserError(f"run dir {args.run_dir} does not exist")
    checkpoint = runs.latest_checkpoint(args.run_dir, echo=lambda line: print(line, file=sys.stderr))
    with ml.Trainer.load(checkpoint, verbose=0, log_formats=(), trust_pickle=args.trust_pickle) as trainer:
        result = trainer.evaluate(n_episodes=args.episodes, deterministic=args.deterministic, seed=args.seed)
        print(f"{checkpoint} ({trainer.env_id}, {trainer.algo}, {trainer.num_timesteps} steps)")
        print(f"{'episode':>7}  {'return':>10}  {'length':>6}")
        for k, (ret, length) in enumerate(zip(result["returns"], result["lengths"])):
            print(f"{k:>7}  {ret:>10.2f}  {length:>6}")
        print(f"mean return {result['mean_return']:.2f} +- {result['std_return']:.2f} (std)")
        if args.video:
            from marl_lookahead.algos.normalization import raw_observation_models
            from marl_lookahead.video import record_episode

            video = record_episode(
                raw_observation_models(trainer.models, trainer.normalizer),
                trainer.env_id,
                args.video,
                deterministic=args.deterministic,
                seed=args.seed,
                **trainer.env_kwargs,
            )
            print(f"video: {video['path']} ({video['frames']} frames, return {video['return']:.2f})")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from marl_lookahead.plotting import plot_runs

    for run in args.runs:
        if not Path(run).exists():
            raise UserError(f"run dir {run} does not exist")
    out = plot_runs(args.runs, args.out, x=args.x)
    print(f"wrote {out} and {out.with_suffix('.csv')}")
    return 0


TRUST_PICKLE_HELP = (
    "also open run folders of older versions, by unpickling their SB3 zips (or Ray's tuner.pkl): this runs any "
    "code they hold, so only for folders you trust (docs/security.md)"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="marl-lookahead", description=__doc__.splitlines()[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="print the traceback of any error")
    sub = parser.add_subparsers(dest="command", required=True)
    envs = sub.add_parser("envs", parents=[common], help="list registered env ids")
    envs.add_argument("--namespace", help="only ids under this namespace, e.g. mamujoco or toy")
    envs.set_defaults(func=cmd_envs)
    from marl_lookahead.sweep import BACKENDS, BASE_ALGOS  # light: --help imports neither torch nor SB3

    train = sub.add_parser("train", parents=[common], help="train agents on an env (one dir per seed)")
    train.add_argument("env", nargs="?", help="registered env id, e.g. mamujoco/HalfCheetah-2x3-v0")
    train.add_argument("--algo", choices=BASE_ALGOS, help="default: happo with --preset, else the Trainer's")
    train.add_argument("--lookahead", action="store_true", help="the paper's lookahead double-update")
    train.add_argument("--steps", type=int, help="env steps in total (default 100000)")
    train.add_argument("--seed", type=int, help="seed of the run (default: the config's seed, else 0)")
    train.add_argument("--seeds", help="several seeds, comma-separated (overrides --seed)")
    train.add_argument("--n-envs", type=int, dest="n_envs")
    train.add_argument(
        "--preset",
        help="'paper': the task's reference hyperparameters (its default regime: grl2 on the six suite tasks, "
        "harl on the other MA-MuJoCo tasks), or a regime of the task ('harl', 'grl2'); with --lookahead its lookahead "
        "settings too",
    )
    train.add_argument(
        "--config",
        help="YAML run config: env, steps, seed, checkpoint_every, ppo, vec, any Trainer argument (see run_config.py)",
    )
    train.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")
    train.add_argument("--out", help="run group directory; seeds go to OUT/seed-S")
    train.add_argument(
        "--resume", metavar="RUN_DIR", help="continue runs/NAME/seed-S from its newest checkpoint that verifies"
    )
    train.add_argument(
        "--overwrite", action="store_true", help="start over in --out's seed dirs that hold a run (moves it aside)"
    )
    train.add_argument("--trust-pickle", action="store_true", help=TRUST_PICKLE_HELP)
    train.add_argument("--workers", type=int, default=1, help="seeds trained in parallel processes")
    train.add_argument(
        "--threads", type=int, help="torch intra-op threads per training process (default 1: right for small nets)"
    )
    train.add_argument("--no-progress", action="store_true", help="SB3 stdout tables instead of a progress bar")
    train.set_defaults(func=cmd_train)

    sweep = sub.add_parser(
        "sweep", parents=[common], help="run a sweep spec (see marl_lookahead/sweep_spec.py for its keys)"
    )
    sweep.add_argument("spec", nargs="?", help="YAML sweep spec")
    sweep.add_argument("--resume", metavar="SWEEP_DIR", help="finish a sweep whose driver stopped")
    sweep.add_argument("--backend", choices=BACKENDS, help="override the spec's backend")
    sweep.add_argument("--address", help="Ray cluster address ('auto' on a cluster node); default RAY_ADDRESS")
    sweep.add_argument("--trust-pickle", action="store_true", help=TRUST_PICKLE_HELP)
    sweep.set_defaults(func=cmd_sweep)

    evaluate = sub.add_parser("eval", parents=[common], help="evaluate a run directory or checkpoint")
    evaluate.add_argument("run_dir")
    evaluate.add_argument("--episodes", type=int, default=10)
    evaluate.add_argument("--deterministic", action="store_true")
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument("--video", help="also record one episode to this .mp4/.gif")
    evaluate.add_argument("--trust-pickle", action="store_true", help=TRUST_PICKLE_HELP)
    evaluate.set_defaults(func=cmd_eval)

    plot = sub.add_parser("plot", parents=[common], help="learning curves of run groups")
    plot.add_argument("runs", nargs="+", help="run groups (runs/NAME with seed-*/) or single seed dirs")
    plot.add_argument("--out", default="curves.png")
    plot.add_argument("--x", choices=("steps", "time"), default="steps")
    plot.set_defaults(func=cmd_plot)

    from marl_lookahead.demo import MINUTES  # light: the demo imports its stack when it runs

    demo = sub.add_parser(
        "demo", parents=[common], help=f"the README's main job (~{MINUTES['full']} min on 2 idle cores)"
    )
    demo.add_argument(
        "--quick", action="store_true", help=f"a shorter version (~{MINUTES['quick']} min on 2 idle cores; CI runs it)"
    )
    demo.add_argument("--out", default="runs/demo", help="where the plots and runs go")
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from marl_lookahead.cli_errors import run_command

    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), "")  # for the error line, before parsing
    return run_command(command, lambda: _dispatch(argv), debug="--debug" in argv)


def _dispatch(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)
