"""Learning curves over seeds: mean and standard error of the deterministic evaluation return.

    python benchmarks/learning.py --env mamujoco/HalfCheetah-2x3-v0 --algo happo,mappo --steps 1000000 \
        --seeds 3 --sb3-reference HalfCheetah-v5 --out benchmarks/out/halfcheetah-2x3
    python benchmarks/learning.py --env mamujoco/HalfCheetah-2x3-v0 --steps 1000000 --seeds 3 --workers 2 \
        --algo happo,lookahead-happo,lookahead-happo+behaviour --variants '{"behaviour": {"clip_around": "behaviour"}}'

Each run uses ``presets(env, algo)``, with ``--ppo`` / ``--trainer`` JSON replacing top-level keys of its
two parts (the SB3 reference uses the same PPO settings and n_envs on the single-agent env), and is
evaluated every ``--eval-every`` steps (rounded up to whole iterations). ``lookahead-<algo>`` runs the
same algo and hyperparameters with the preset's ``LookaheadConfig`` (``--lookahead`` JSON overrides
it); ``lookahead-<algo>+<name>`` further applies ``--variants[name]``. Writes ``<out>/curves.csv``
(algo, seed, steps, eval_return, eval_success, wall_s), ``<out>/summary.csv`` (algo, steps, mean, stderr,
success, success_stderr, n_seeds, wall_s; success is NaN for envs without a success flag),
``<out>/curves.png`` and, for lookahead runs, ``<out>/lookahead.csv`` (every iteration's kl_gain, rho,
model quality and wall-time split) and ``<out>/kl_gain.png``; prints the final returns, wall times, the
wall time per real step of each lookahead kind relative to its plain algo, its time split and its mean kl_gain.
The files are rewritten after every finished run, so an interrupted batch keeps what it finished;
``--include`` adds an earlier run's ``summary.csv`` (same machine, same presets) to the plot and the report.

The runs go through the sweep engine of :mod:`marl_lookahead.sweep` (its process pool, its summary and
its curves); ``marl-lookahead sweep`` is the resumable, Ray-backed way to run plain and lookahead kinds.
This module imports ``marl_lookahead`` only inside its functions: ``lookahead_study.py`` imports
:func:`mean_and_stderr` and :func:`write_csv` before it decides which ``marl_lookahead`` to load, so
those two stay free of it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np

ALGOS = ("ippo", "mappo", "happo")
LOOKAHEAD_LOGS = (
    "active", "kl_gain", "rho_mean", "rho_max", "rho_truncated_fraction", "model_holdout_mse", "model_reward_r2",
    "model_disagreement", "time_model_fit", "time_model_rollout", "time_lookahead_update", "time_real_rollout",
    "time_real_update",
)  # fmt: skip


def parse_kind(kind: str) -> tuple[str, bool, str | None]:
    """``"lookahead-happo+name"`` -> ``("happo", True, "name")`` (:func:`marl_lookahead.sweep.parse_kind`)."""
    from marl_lookahead.sweep import parse_kind as parse

    return parse(kind)


def lookahead_recorder(kind: str, seed: int, rows: list[dict]):
    """An SB3 callback appending the trainer's ``lookahead/`` logs and phase times after every iteration."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Recorder(BaseCallback):
        def _on_step(self) -> bool:
            trainer = self.model
            logs = {**trainer.lookahead_logs, **{f"time_{k}": v for k, v in trainer.times.items()}}
            rows.append(
                dict(
                    algo=kind,
                    seed=seed,
                    steps=trainer.num_timesteps,
                    **{k: logs.get(k, "") for k in LOOKAHEAD_LOGS},
                )
            )
            return True

    return Recorder()


def run_one(
    kind: str, env: str, seed: int, steps: int, eval_every: int, eval_episodes: int, overrides: dict
) -> tuple[list[dict], list[dict]]:
    """One training run; ``kind`` is an algo, ``lookahead-<algo>[+variant]`` or ``sb3:<gym id>``.
    Returns one row per evaluation and, for lookahead runs, one row per iteration."""
    import torch as th

    from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models, presets

    th.set_num_threads(1)
    algo, lookahead, variant = parse_kind(kind)
    cfg = presets(env, "happo" if kind.startswith("sb3:") else algo)
    for part in ("ppo", "trainer", "lookahead"):
        cfg[part].update(overrides[part])
    if variant is not None:
        cfg["lookahead"].update(overrides["variants"][variant])
    iteration = cfg["trainer"]["n_envs"] * cfg["ppo"]["n_steps"]
    eval_every = iteration * math.ceil(eval_every / iteration)
    lookahead_rows: list[dict] = []
    if kind.startswith("sb3:"):
        learn, evaluate, steps_done = _sb3_side(kind[4:], cfg, seed, eval_episodes)
    else:
        trainer = Trainer(
            env,
            agent_models(env, seed=seed, **cfg["ppo"]),
            seed=seed,
            verbose=0,
            lookahead=LookaheadConfig.from_dict(cfg["lookahead"]) if lookahead else False,
            **cfg["trainer"],
        )
        recorder = lookahead_recorder(kind, seed, lookahead_rows) if lookahead else None
        learn = lambda n: trainer.learn(n, callback=recorder)  # noqa: E731

        def evaluate() -> tuple[float, float]:
            result = trainer.evaluate(eval_episodes, seed=10_000 + seed)
            return result["mean_return"], result.get("success_rate", math.nan)

        steps_done = lambda: trainer.num_timesteps  # noqa: E731
    rows, wall = [], 0.0
    while True:
        rows.append(
            dict(algo=kind, seed=seed, steps=steps_done(), **dict(zip(("eval_return", "eval_success"), evaluate())),
                 wall_s=round(wall, 2))
        )  # fmt: skip
        print(
            f"{kind} seed {seed}: {rows[-1]['steps']} steps, return {rows[-1]['eval_return']:.1f}"
            + ("" if math.isnan(rows[-1]["eval_success"]) else f", success {rows[-1]['eval_success']:.2f}"),
            flush=True,
        )
        if steps_done() >= steps:
            return rows, lookahead_rows
        tic = time.perf_counter()
        learn(eval_every)
        wall += time.perf_counter() - tic  # training time only, evaluations excluded


def _sb3_side(gym_id: str, cfg: dict, seed: int, eval_episodes: int):
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    model = PPO(
        "MlpPolicy",
        make_vec_env(gym_id, n_envs=cfg["trainer"]["n_envs"], seed=seed),
        seed=seed,
        device="cpu",
        **cfg["ppo"],
    )
    eval_env = gym.make(gym_id)
    eval_env.reset(seed=10_000 + seed)

    def learn(n: int) -> None:
        model.learn(n, reset_num_timesteps=False)

    def evaluate() -> tuple[float, float]:
        mean = evaluate_policy(model, eval_env, n_eval_episodes=eval_episodes, deterministic=True)[0]
        return float(mean), math.nan

    return learn, evaluate, lambda: model.num_timesteps


def summarize(rows: list[dict]) -> list[dict]:
    """Mean and standard error over seeds of each algo's k-th evaluation: return (``mean``, ``stderr``)
    and, for envs that report success, success rate (``success``, ``success_stderr``; NaN otherwise)
    (:func:`marl_lookahead.sweep.summarize`)."""
    from marl_lookahead.sweep import summarize as summarize_rows

    return summarize_rows(rows)


def mean_and_stderr(values: list[float]) -> tuple[float, float]:
    """Mean and standard error over seeds (0 for one seed; NaN for NaN values). The same as
    :func:`marl_lookahead.sweep.mean_and_stderr`, kept here free of ``marl_lookahead`` (module doc)."""
    values = np.asarray(values, dtype=float)
    return float(values.mean()), float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0


def plot(summary: list[dict], env: str, path: Path) -> None:
    """Return curves (and success-rate curves where the env reports success) with one standard error
    (:func:`marl_lookahead.sweep.plot_curves`)."""
    from marl_lookahead.sweep import plot_curves

    plot_curves(summary, path, title=env)


def report_lookahead(kind: str, summary: list[dict], rows: list[dict]) -> None:
    """Print a lookahead kind's mean kl_gain, its time split after warm-up and its wall time per real
    step relative to the plain algo, when that ran too."""
    algo, lookahead, _ = parse_kind(kind)
    active = [r for r in rows if r["algo"] == kind and r["active"] == 1.0]
    if not lookahead or not active:
        return
    gains = np.array([r["kl_gain"] for r in active], dtype=float)
    split = {k[5:]: float(np.mean([r[k] for r in active])) for k in LOOKAHEAD_LOGS if k.startswith("time_")}
    total = sum(split.values())
    print(
        f"{kind}: kl_gain mean {gains.mean():.2e} (positive in {np.mean(gains > 0):.0%} of {len(gains)} lookahead "
        f"iterations); seconds per lookahead iteration: "
        + ", ".join(f"{k} {v:.3f} ({v / total:.0%})" for k, v in split.items())
    )
    plain = [r for r in summary if r["algo"] == algo]
    mine = [r for r in summary if r["algo"] == kind]
    if plain:
        ratio = (mine[-1]["wall_s"] / mine[-1]["steps"]) / (plain[-1]["wall_s"] / plain[-1]["steps"])
        print(f"{kind}: training wall time per real step {ratio:.2f}x {algo}'s (whole runs, warm-up included)")


def plot_kl_gain(rows: list[dict], env: str, path: Path) -> None:
    """The paper's Figure 5 quantity over training: mean and range over seeds of each lookahead kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for kind in dict.fromkeys(r["algo"] for r in rows):
        active = [r for r in rows if r["algo"] == kind and float(r["active"]) == 1.0]
        steps = sorted({int(r["steps"]) for r in active})
        gains = [[float(r["kl_gain"]) for r in active if int(r["steps"]) == s] for s in steps]
        ax.plot(steps, [np.mean(g) for g in gains], label=kind)
        ax.fill_between(steps, [min(g) for g in gains], [max(g) for g in gains], alpha=0.2)
    ax.axhline(0.0, color="gray", lw=0.8)
    ax.set(xlabel="env steps", ylabel="KL(new || start) - KL(new || lookahead)", title=env)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def read_summary(path: str) -> list[dict]:
    """Rows of an earlier run's ``summary.csv`` with their numeric fields parsed
    (:func:`marl_lookahead.sweep.read_summary`)."""
    from marl_lookahead.sweep import read_summary as read

    return read(path)


def write_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` as a CSV file (kept free of ``marl_lookahead``, see the module doc)."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True)
    parser.add_argument(
        "--algo",
        default="happo",
        help=f"comma-separated, from {ALGOS}, each optionally as lookahead-<algo>[+variant]",
    )
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1")
    parser.add_argument("--eval-every", type=int, default=None, help="default: steps / 20")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--ppo", type=json.loads, default={}, help="JSON overriding the preset's PPO kwargs")
    parser.add_argument("--trainer", type=json.loads, default={}, help="JSON overriding its Trainer kwargs")
    parser.add_argument("--lookahead", type=json.loads, default={}, help="JSON overriding its LookaheadConfig")
    parser.add_argument("--variants", type=json.loads, default={}, help='JSON {"name": LookaheadConfig overrides}')
    parser.add_argument("--sb3-reference", default=None, help="single-agent gym id, e.g. HalfCheetah-v5")
    parser.add_argument("--workers", type=int, default=1, help="runs in parallel processes")
    parser.add_argument("--out", default="benchmarks/out/learning")
    parser.add_argument(
        "--include",
        type=read_summary,
        default=[],
        help="a summary.csv of an earlier run on this machine, drawn and reported beside this run's kinds",
    )
    args = parser.parse_args()
    algos = args.algo.split(",")
    bad = [a for a in algos if parse_kind(a)[0] not in ALGOS or (parse_kind(a)[2] and not parse_kind(a)[1])]
    bad += [a for a in algos if parse_kind(a)[2] not in (None, *args.variants)]
    if bad:
        parser.error(f"--algo {bad} not allowed; use {ALGOS}, lookahead-<algo> or lookahead-<algo>+<a --variants key>")
    kinds = algos + ([f"sb3:{args.sb3_reference}"] if args.sb3_reference else [])
    clash = sorted({r["algo"] for r in args.include} & set(kinds))
    if clash:
        parser.error(f"--include holds {clash}, which this run trains too; include only other kinds")
    eval_every = args.eval_every or max(1, args.steps // 20)
    overrides = {
        "ppo": args.ppo,
        "trainer": args.trainer,
        "lookahead": args.lookahead,
        "variants": args.variants,
    }
    jobs = [  # seed-major, so that an interrupted batch still holds every kind's first seeds
        (k, args.env, s, args.steps, eval_every, args.eval_episodes, overrides)
        for s in range(args.seeds)
        for k in kinds
    ]
    out = Path(args.out)
    os.makedirs(out, exist_ok=True)
    rows: list[dict] = []
    lookahead_rows: list[dict] = []
    from marl_lookahead.sweep import process_pool

    with process_pool(args.workers) as pool:
        for curve, per_iteration in pool.map(run_one, *zip(*jobs)):
            rows += curve  # results are rewritten after every finished run
            lookahead_rows += per_iteration
            summary = summarize(rows)
            write_csv(out / "curves.csv", rows)
            write_csv(out / "summary.csv", summary)
            plot(summary + args.include, args.env, out / "curves.png")
            if lookahead_rows:
                write_csv(out / "lookahead.csv", lookahead_rows)
                plot_kl_gain(lookahead_rows, args.env, out / "kl_gain.png")
    summary = summary + args.include
    kinds = list(dict.fromkeys(r["algo"] for r in summary))
    for algo in kinds:
        last = [r for r in summary if r["algo"] == algo][-1]
        success = float(last.get("success", math.nan))
        print(
            f"{algo}: final return {last['mean']:.1f} +- {last['stderr']:.1f} (SE, {last['n_seeds']} seeds) at "
            f"{last['steps']} steps"
            + ("" if math.isnan(success) else f", success rate {success:.2f} +- {float(last['success_stderr']):.2f}")
            + f", training wall time {last['wall_s']:.0f} s per run"
        )
    for algo in kinds:
        report_lookahead(algo, summary, lookahead_rows)
    print(
        f"wrote {out / 'curves.csv'}, {out / 'summary.csv'}, {out / 'curves.png'}"
        + (f", {out / 'lookahead.csv'}, {out / 'kl_gain.png'}" if lookahead_rows else "")
    )


if __name__ == "__main__":
    main()
