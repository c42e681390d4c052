"""Sweeps: a grid of envs x algos x seeds x config overrides, each trial one ordinary run directory.

>>> import marl_lookahead as ml
>>> ml.sweep({"envs": ["toy/TwoVariable-v0"], "algos": ["mappo", "lookahead-happo"], "seeds": 3,
...           "steps": 20_000, "eval": {"every": 2_000}, "storage": "runs/sweeps", "name": "tv"})

A trial is :func:`marl_lookahead.runs.train_run` on ``<storage>/<name>/runs/<env>/<label>/seed-S``
(``config.yaml``, ``progress.csv``, ``evaluations.csv``, ``checkpoints/``, ``final/``). Backends:

* ``"ray"``: every trial is a Ray Tune trial. Its checkpoints are reported to Tune as the trial's
  checkpoints, ``FailureConfig(max_failures)`` restarts a failed trial, which resumes from its newest
  verified checkpoint, and ``resume=True`` continues a sweep whose driver died: a new Tune experiment
  of the trials whose run dirs are not finished, each resumed from its own newest checkpoint (Tune's
  pickled state in ``tune/`` is only read, by ``Tuner.restore``, with ``trust_pickle=True``). Ray runs
  embedded on this machine (``ray.init(num_cpus=..., include_dashboard=False)``) unless ``address``
  (or ``RAY_ADDRESS``) names a cluster; a cluster needs ``storage`` on a filesystem every node mounts.
* ``"local"``: a pool of ``workers`` spawned processes on this machine (no Ray); a failed trial is
  retried from its checkpoint up to ``max_failures`` times, and ``resume=True`` re-runs what is not
  finished.

After every finished trial and at the end, ``summary.csv`` (per env, group and evaluation: mean and
standard error over seeds) and ``curves.png`` are written to the sweep directory.
"""

from __future__ import annotations

import copy
import csv
import itertools
import math
import multiprocessing
import os
import shutil
import signal
import sys
import types
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from marl_lookahead import runs
from marl_lookahead.optional import init_ray
from marl_lookahead.run_checks import MAX_STEPS

SPEC_FILE, SUMMARY, CURVES, TUNE_DIR, TRIAL_LOG = "spec.yaml", "summary.csv", "curves.png", "tune", "trial.log"
BACKENDS = ("ray", "local")
SPEC_KEYS = {
    "name": "name of the sweep directory under storage (default: 'sweep')",
    "storage": "folder holding the sweep directory (default: runs/sweeps; shared by all nodes on a cluster)",
    "envs": "registered env ids (list)",
    "algos": "algos: ippo, mappo, happo, lookahead-<algo>, lookahead-<algo>+<variant>",
    "variants": "{name: LookaheadConfig overrides} for lookahead-<algo>+<name>",
    "seeds": "an integer N (seeds 0..N-1) or a list of seeds",
    "steps": "env steps per trial",
    "preset": "null, 'paper' (each env's reference hyperparameters) or a regime every env has ('harl', 'grl2')",
    "config": "run config keys applied to every trial (see marl_lookahead.runs)",
    "grid": "{dotted run config key: [values]}: every combination is its own group",
    "eval": "{every: env steps between evaluations, episodes: per evaluation}",
    "checkpoint_every": "env steps between checkpoints (default: eval.every, else steps / 10)",
    "keep_checkpoints": "newest periodic checkpoints kept per trial (default 3)",
    "resources": "{cpu: CPUs per trial (also its torch threads), gpu: GPUs per trial} (default {cpu: 1, gpu: 0})",
    "max_failures": "restarts of a failed trial from its newest checkpoint (default 2)",
    "backend": "'ray' (default) or 'local'",
    "address": "Ray cluster address ('auto', 'ray://host:10001', ...); default RAY_ADDRESS, else embedded",
    "num_cpus": "CPUs of the embedded Ray (default: all of this machine)",
    "workers": "trials at once on the local backend (default: CPUs / resources.cpu)",
}
BASE_ALGOS = ("ippo", "mappo", "happo")
MAX_TRIALS = 10_000  # trials of one sweep (seeds x envs x algos x grid combinations)
EXECUTION_KEYS = ("backend", "address", "num_cpus", "workers")  # where a sweep runs, not what it computes


class SweepSpecError(ValueError):
    """A sweep spec that cannot run (unknown key, env or algo; bad value; resources beyond the cluster)."""


class SweepError(RuntimeError):
    """Some trials failed after all their restarts; the others finished and are summarized.

    :ivar failed: ``{run_dir: error text}``.
    """

    def __init__(self, message: str, failed: dict[str, str]) -> None:
        super().__init__(message)
        self.failed = failed


@dataclass(frozen=True)
class Trial:
    """One run of the sweep: ``config`` (a full run config) trained in ``run_dir``."""

    env: str
    label: str  # the group: the algo kind, plus the grid values
    seed: int
    config: dict[str, Any]
    run_dir: str


# ---------------------------------------------------------------------- the spec
def load_spec(path: str | Path) -> dict[str, Any]:
    """Read a YAML sweep spec (``name`` defaults to the file's stem)."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise SweepSpecError(f"cannot read sweep spec {path}: {error}") from None
    if not isinstance(data, Mapping):
        raise SweepSpecError(f"sweep spec {path} must be a mapping of keys to values, got {type(data).__name__}")
    return {"name": Path(path).stem, **data}


def check_spec(spec: Mapping[str, Any]) -> dict[str, Any]:
    """The spec with its defaults filled in; anything wrong raises :class:`SweepSpecError` (one line)."""
    if not isinstance(spec, Mapping):
        raise SweepSpecError(f"a sweep spec must be a mapping, got {type(spec).__name__}")
    unknown = sorted(str(k) for k in spec if k not in SPEC_KEYS)
    if unknown:
        raise SweepSpecError(f"unknown sweep spec key(s) {unknown}; known keys: {', '.join(SPEC_KEYS)}")
    for key in ("envs", "algos", "steps"):
        if key not in spec:
            raise SweepSpecError(f"sweep spec needs {key!r} ({SPEC_KEYS[key]})")
    out = copy.deepcopy(dict(spec))
    out.setdefault("name", "sweep")
    out.setdefault("storage", "runs/sweeps")
    name = out["name"]
    _check(
        out,
        "name",
        isinstance(name, str) and name not in ("", ".", "..") and not set(name) & {"/", "\\", "\0"},
        "one path component (a non-empty string without '/', not '.' or '..')",
    )
    for key in ("envs", "algos"):
        if isinstance(out[key], str):
            out[key] = [out[key]]
        if not (isinstance(out[key], list) and out[key] and all(isinstance(v, str) for v in out[key])):
            raise SweepSpecError(f"sweep spec {key!r} must be a non-empty list of strings, got {spec[key]!r}")
    from marl_lookahead.envs.registry import spec as env_spec

    for env in out["envs"]:
        try:
            env_spec(env)
        except ValueError as error:
            raise SweepSpecError(f"sweep spec 'envs': {error}") from None
    out.setdefault("variants", {})
    _check(out, "variants", isinstance(out["variants"], Mapping), "a mapping {name: LookaheadConfig overrides}")
    for kind in out["algos"]:
        algo, lookahead, variant = parse_kind(kind)
        if algo not in BASE_ALGOS or (variant is not None and (not lookahead or variant not in out["variants"])):
            raise SweepSpecError(
                f"sweep spec 'algos': {kind!r} is not allowed; use {', '.join(BASE_ALGOS)}, lookahead-<algo> "
                f"or lookahead-<algo>+<a 'variants' key> (variants: {sorted(out['variants'])})"
            )
    seeds = out.setdefault("seeds", 1)
    if _is_int(seeds) and seeds > MAX_TRIALS:
        raise SweepSpecError(f"sweep spec 'seeds' {seeds} is more seeds than a sweep may have ({MAX_TRIALS} trials)")
    if _is_int(seeds) and seeds >= 1:
        out["seeds"] = list(range(seeds))
    elif not (isinstance(seeds, list) and seeds and all(_is_int(s) for s in seeds) and len(set(seeds)) == len(seeds)):
        raise SweepSpecError(
            f"sweep spec 'seeds' must be a positive integer or a list of distinct integers, got {seeds!r}"
        )
    steps_ok = _is_int(out["steps"]) and 1 <= out["steps"] <= MAX_STEPS
    _check(out, "steps", steps_ok, f"an integer in [1, {MAX_STEPS}]")
    out.setdefault("preset", None)
    _check(out, "preset", out["preset"] is None or isinstance(out["preset"], str), "null, 'paper' or a regime name")
    for env in out["envs"] if out["preset"] is not None else ():
        try:
            runs.preset_regime(env, out["preset"])
        except ValueError as error:  # no preset for env, or not one of its names
            raise SweepSpecError(f"sweep spec 'preset': {error}") from None
    out.setdefault("config", {})
    _check(out, "config", isinstance(out["config"], Mapping), "a mapping of run config keys")
    out.setdefault("grid", {})
    grid_ok = isinstance(out["grid"], Mapping) and all(isinstance(v, list) and v for v in out["grid"].values())
    _check(out, "grid", grid_ok, "a mapping {dotted run config key: non-empty list of values}")
    _check(out, "eval", isinstance(out.get("eval") or {}, Mapping), "a mapping {every: ..., episodes: ...}")
    evaluation = {"every": 0, "episodes": runs.DEFAULT_EVAL_EPISODES, **(out.get("eval") or {})}
    bad_eval = sorted(set(evaluation) - {"every", "episodes"})
    _check(
        out,
        "eval",
        not bad_eval
        and _is_int(evaluation["every"])
        and evaluation["every"] >= 0
        and _is_int(evaluation["episodes"])
        and evaluation["episodes"] >= 1,
        "{every: integer >= 0, episodes: positive integer}",
    )
    out["eval"] = evaluation
    out.setdefault("checkpoint_every", evaluation["every"] or max(1, out["steps"] // 10))
    out.setdefault("keep_checkpoints", runs.DEFAULT_KEEP)
    _check(out, "resources", isinstance(out.get("resources") or {}, Mapping), "a mapping {cpu: ..., gpu: ...}")
    resources = {"cpu": 1, "gpu": 0, **(out.get("resources") or {})}
    _check(
        out,
        "resources",
        set(resources) <= {"cpu", "gpu"}
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 for v in resources.values()),
        "{cpu: number >= 0, gpu: number >= 0}",
    )
    out["resources"] = resources
    out.setdefault("max_failures", 2)
    _check(out, "max_failures", _is_int(out["max_failures"]) and out["max_failures"] >= 0, "an integer >= 0")
    out.setdefault("backend", "ray")
    _check(out, "backend", out["backend"] in BACKENDS, f"one of {BACKENDS}")
    out.setdefault("address", None)
    _check(out, "address", out["address"] is None or isinstance(out["address"], str), "null or a string")
    out.setdefault("num_cpus", None)
    _check(
        out,
        "num_cpus",
        out["num_cpus"] is None or _is_int(out["num_cpus"]) and out["num_cpus"] >= 1,
        "null or a positive integer",
    )
    out.setdefault("workers", None)
    _check(
        out,
        "workers",
        out["workers"] is None or _is_int(out["workers"]) and out["workers"] >= 1,
        "null or a positive integer",
    )
    n_trials = len(out["seeds"]) * len(out["envs"]) * len(out["algos"]) * math.prod(map(len, out["grid"].values()))
    if n_trials > MAX_TRIALS:
        raise SweepSpecError(f"sweep spec has {n_trials} trials (seeds x envs x algos x grid), more than {MAX_TRIALS}")
    trials(out)  # every trial's run config must validate
    return out


def _check(spec: Mapping[str, Any], key: str, ok: bool, allowed: str) -> None:
    if not ok:
        raise SweepSpecError(f"sweep spec {key!r} must be {allowed}, got {spec.get(key)!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse_kind(kind: str) -> tuple[str, bool, str | None]:
    """``"lookahead-happo+name"`` -> ``("happo", True, "name")``; ``"mappo"`` -> ``("mappo", False, None)``."""
    base, _, variant = kind.partition("+")
    lookahead = base.startswith("lookahead-")
    return base.removeprefix("lookahead-"), lookahead, variant or None


def sweep_dir(spec: Mapping[str, Any]) -> Path:
    return Path(spec["storage"]).absolute() / spec["name"]


def trials(spec: Mapping[str, Any]) -> list[Trial]:
    """The trials of a checked spec, seed-major (an interrupted sweep holds every group's first seeds)."""
    keys = list(spec["grid"])
    combos = list(itertools.product(*spec["grid"].values())) or [()]
    out = []
    for seed, env, kind, combo in itertools.product(spec["seeds"], spec["envs"], spec["algos"], combos):
        algo, lookahead, variant = parse_kind(kind)
        config = runs.preset_config(env, algo, spec["preset"]) if spec["preset"] else {}
        config = {**config, **copy.deepcopy(dict(spec["config"]))}
        config.update(
            env=env,
            algo=algo,
            seed=seed,
            steps=spec["steps"],
            eval_every=spec["eval"]["every"],
            eval_episodes=spec["eval"]["episodes"],
            checkpoint_every=spec["checkpoint_every"],
            keep_checkpoints=spec["keep_checkpoints"],
        )
        config.setdefault("threads", max(1, int(spec["resources"]["cpu"])))  # torch threads: the trial's CPUs
        label = ",".join([kind, *(f"{k}={v}" for k, v in zip(keys, combo))])
        try:
            if lookahead:  # with a preset, the lookahead settings of the same regime, written out
                overrides = dict(spec["variants"][variant]) if variant else {}
                if spec["preset"]:
                    config["lookahead"] = runs.preset_lookahead(env, spec["preset"], **overrides)
                else:
                    config["lookahead"] = overrides or True
            for key, value in zip(keys, combo):
                runs.apply_set(config, f"{key}={yaml.safe_dump(value, default_flow_style=True).strip()}")
            config = runs.validate(config)
        except runs.ConfigError as error:
            raise SweepSpecError(f"sweep spec trial {env} {label} seed {seed}: {error}") from None
        run_dir = sweep_dir(spec) / "runs" / env.replace("/", "_") / label / f"seed-{seed}"
        out.append(Trial(env, label, seed, config, str(run_dir)))
    return out


# ---------------------------------------------------------------------- running
def sweep(
    spec: Mapping[str, Any] | str | Path,
    *,
    resume: bool = False,
    trust_pickle: bool = False,
    echo: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Run a sweep (a spec mapping, or the path of a YAML spec); returns the summary rows.

    ``resume=True`` takes the spec saved in the sweep directory (pass that directory, or the spec) and
    finishes what is not finished from the run dirs: completed trials are not run again, the others
    resume from their checkpoints. ``trust_pickle=True`` lets the Ray backend restore Tune's pickled
    experiment state instead, and lets trials resume checkpoints of older versions (both unpickle).

    :raises SweepSpecError: the spec cannot run. :raises SweepError: trials failed for good.
    """
    if resume and isinstance(spec, (str, Path)) and Path(spec).is_dir():
        spec = load_spec(Path(spec) / SPEC_FILE)
    elif isinstance(spec, (str, Path)):
        spec = load_spec(spec)
    spec = check_spec(spec)
    spec["storage"] = str(Path(spec["storage"]).absolute())
    folder = sweep_dir(spec)
    if resume:
        saved = folder / SPEC_FILE
        if not saved.is_file():
            raise SweepSpecError(f"cannot resume: {saved} does not exist (was the sweep ever started?)")
        before = {k: v for k, v in check_spec(load_spec(saved)).items() if k not in EXECUTION_KEYS}
        if before != {k: v for k, v in spec.items() if k not in EXECUTION_KEYS}:
            raise SweepSpecError(
                f"cannot resume: the spec differs from the one saved in {saved} (only "
                f"{', '.join(EXECUTION_KEYS)} may change)"
            )
    elif (folder / SPEC_FILE).is_file():
        raise SweepSpecError(
            f"{folder} holds a sweep already; resume it with --resume {folder} or pick another name/storage"
        )
    check_resources(spec)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / SPEC_FILE).write_text(yaml.safe_dump(dict(spec), sort_keys=False))
    todo = trials(spec)
    echo(f"sweep {folder}: {len(todo)} trials on the {spec['backend']} backend")
    runner = _run_ray if spec["backend"] == "ray" else _run_local
    failed = runner(spec, todo, resume, trust_pickle, echo)
    summary = write_summary(folder, todo)
    echo(f"wrote {folder / SUMMARY} and {folder / CURVES}")
    if failed:
        lines = "; ".join(f"{d}: {e}" for d, e in failed.items())
        raise SweepError(
            f"{len(failed)} of {len(todo)} trials failed after {spec['max_failures']} restart(s): {lines}", failed
        )
    return summary


def check_resources(spec: Mapping[str, Any]) -> None:
    """Per-trial resources must fit the machine (local) or the Ray cluster (ray; starts or joins it)."""
    if spec["backend"] == "ray":
        cluster = init_ray(spec["address"], spec["num_cpus"]).cluster_resources()
        where = "the Ray cluster's"
    else:
        cluster, where = {"CPU": os.cpu_count() or 1, "GPU": 0}, "this machine's (the local backend places no GPUs)"
    for name, key in (("cpu", "CPU"), ("gpu", "GPU")):
        if spec["resources"][name] > cluster.get(key, 0):
            raise SweepSpecError(
                f"sweep spec 'resources' {name}={spec['resources'][name]} per trial exceeds "
                f"{where} {cluster.get(key, 0):g} {key}(s)"
            )


def run_trial(
    config: dict[str, Any],
    run_dir: str,
    on_checkpoint: runs.OnCheckpoint | None = None,
    trust_pickle: bool = False,
) -> dict[str, Any]:
    """One trial: a new run in ``run_dir``, or a resumed one when it holds a config already (what the
    resume did is appended to ``<run_dir>/trial.log``)."""
    resume = (Path(run_dir) / runs.CONFIG).is_file()

    def log(line: str) -> None:
        with open(Path(run_dir) / TRIAL_LOG, "a") as handle:
            handle.write(line + "\n")

    return runs.train_run(
        config,
        run_dir,
        resume=resume,
        trust_pickle=trust_pickle,
        progress_bar=None,
        echo=log,
        on_checkpoint=on_checkpoint,
    )


def _run_local(
    spec: dict[str, Any], todo: list[Trial], resume: bool, trust_pickle: bool, echo: Callable[[str], None]
) -> dict[str, str]:
    """Trials in a process pool, each retried from its checkpoint up to ``max_failures`` times."""
    cpus = os.cpu_count() or 1
    workers = spec["workers"] or max(1, int(cpus // max(spec["resources"]["cpu"], 1)))
    folder, failed, attempts = sweep_dir(spec), {}, {t.run_dir: 0 for t in todo}
    with process_pool(workers, threads=max(1, int(spec["resources"]["cpu"]))) as pool:
        pending: dict[Future, Trial] = {}

        def submit(trial: Trial) -> None:
            if runs.finished_result(trial.run_dir) is not None:
                return
            pending[pool.submit(run_trial, trial.config, trial.run_dir, trust_pickle=trust_pickle)] = trial

        for trial in todo:
            submit(trial)
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                trial = pending.pop(future)
                try:
                    future.result()
                    echo(f"finished {trial.run_dir}")
                    write_summary(folder, todo)
                except Exception as error:  # noqa: BLE001 -- a trial's failure is reported, others go on
                    attempts[trial.run_dir] += 1
                    if attempts[trial.run_dir] > spec["max_failures"]:
                        failed[trial.run_dir] = f"{type(error).__name__}: {error}"
                    else:
                        echo(
                            f"{trial.run_dir} failed ({type(error).__name__}: {error}); restarting it from "
                            f"its newest checkpoint ({attempts[trial.run_dir]} of {spec['max_failures']})"
                        )
                        submit(trial)
    return failed


@contextmanager
def process_pool(workers: int, threads: int | None = None) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes with ``threads`` torch intra-op threads each (None: 1, the
    Trainer's default for nets of this size); SIGINT/SIGTERM here is passed on to them as SIGTERM (a
    training run there then checkpoints and stops). Used by the local backend, ``train --workers`` and
    ``benchmarks/learning.py``."""

    def forward(_signum: int) -> None:
        for child in multiprocessing.active_children():
            os.kill(child.pid, signal.SIGTERM)

    threads = threads or 1
    with (
        ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=_set_threads, initargs=(threads,)
        ) as pool,
        runs.StopSignals(on_first=forward),
    ):
        yield pool


def _set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


# ---------------------------------------------------------------------- the Ray backend
def _run_ray(
    spec: dict[str, Any], todo: list[Trial], resume: bool, trust_pickle: bool, echo: Callable[[str], None]
) -> dict[str, str]:
    from ray import tune

    folder = sweep_dir(spec)
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")  # frequent on toys
    trainable = tune.with_resources(_tune_trial, {k: v for k, v in spec["resources"].items() if v})
    _announce[0] = echo
    callbacks = [_summary_callback(folder, todo)]
    path = str(folder / TUNE_DIR)
    if resume and trust_pickle and tune.Tuner.can_restore(path):
        echo(f"restoring the Tune experiment in {path} (--trust-pickle: unpickles its state)")
        tuner = tune.Tuner.restore(path, trainable, resume_errored=True)
    else:  # a fresh experiment of the unfinished trials, each resumed from its run dir
        todo = [t for t in todo if runs.finished_result(t.run_dir) is None] if resume else todo
        if not todo:
            return {}
        run_config = tune.RunConfig(
            name=TUNE_DIR,
            storage_path=str(folder),
            verbose=0,
            callbacks=callbacks,
            failure_config=tune.FailureConfig(max_failures=spec["max_failures"]),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=spec["keep_checkpoints"]),
        )
        space = {
            "trial": tune.grid_search(
                [{"config": t.config, "run_dir": t.run_dir, "trust_pickle": trust_pickle} for t in todo]
            )
        }
        tune_config = tune.TuneConfig(
            trial_name_creator=_trial_name, trial_dirname_creator=_trial_name, reuse_actors=True
        )  # a trial process is reused: no import per trial
        tuner = tune.Tuner(trainable, param_space=space, tune_config=tune_config, run_config=run_config)
    results = tuner.fit()
    failed = {}
    for result in results:
        if result.error is not None:
            failed[result.config["trial"]["run_dir"]] = f"{type(result.error).__name__}: {result.error}"
    return failed


def _trial_name(trial: Any) -> str:
    """``<env>_<label>_seed-S`` (the run dir's last three parts), instead of Tune's name of the config."""
    return "_".join(Path(trial.config["trial"]["run_dir"]).parts[-3:])


def _tune_trial(params: dict[str, Any]) -> None:
    """The Tune trainable: the trial's run dir, resumed from Tune's newest checkpoint when it restarts."""
    from ray import tune

    trial = params["trial"]
    run_dir = Path(trial["run_dir"])
    checkpoint = tune.get_checkpoint()
    if checkpoint is not None:
        restore_checkpoint(checkpoint, run_dir)

    def report(path: Path, metrics: dict[str, Any]) -> None:
        tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(str(path)))

    run_trial(trial["config"], str(run_dir), on_checkpoint=report, trust_pickle=trial.get("trust_pickle", False))


def restore_checkpoint(checkpoint: Any, run_dir: Path) -> None:
    """Put Tune's checkpoint back into the run dir when the run dir lacks it (a node that held the run
    dir is gone); the run then resumes from its newest checkpoint that verifies."""
    from marl_lookahead.checkpoint import CheckpointError, verify_checkpoint

    with checkpoint.as_directory() as local:
        local = Path(local)
        try:
            verify_checkpoint(local)
        except CheckpointError:
            return  # not one of ours, or damaged: the run dir's own checkpoints decide
        target = run_dir / runs.CHECKPOINTS / f"step-{runs.checkpoint_steps(local):010d}"
        if (run_dir / runs.FINAL).exists() or target.exists():
            return
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(local, target)


_announce: list[Callable[[str], None]] = [print]  # where the Tune callback reports (set by _run_ray)


def _report(line: str) -> None:
    _announce[0](line)


def _summary_callback(folder: Path, todo: list[Trial]) -> Any:
    """A Tune callback writing the sweep's summary after every finished trial (defined here so that
    this module imports without Ray). Tune pickles it with the experiment, so it holds no ``echo``:
    it reports through :func:`_report`."""
    from ray import tune

    class Summary(tune.Callback):
        def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            _report(f"finished {trial.config['trial']['run_dir']}")
            write_summary(folder, todo)

    return Summary()


# ---------------------------------------------------------------------- the summary
def evaluation_rows(todo: Sequence[Trial]) -> list[dict[str, Any]]:
    """The evaluations of the finished trials: one row per trial and evaluation (env, algo = the
    trial's group label, seed, steps, eval_return, eval_success, wall_s)."""
    rows = []
    for trial in todo:
        if runs.finished_result(trial.run_dir) is None:
            continue
        for row in runs.read_evaluations(trial.run_dir):
            rows.append(
                dict(
                    env=trial.env,
                    algo=trial.label,
                    seed=trial.seed,
                    steps=row["steps"],
                    eval_return=row["eval_return"],
                    eval_success=row["eval_success"],
                    wall_s=row["wall_s"],
                )
            )
    return rows


def write_summary(folder: Path, todo: Sequence[Trial]) -> list[dict[str, Any]]:
    """``summary.csv`` and ``curves.png`` of the finished trials (nothing while none has finished)."""
    summary = summarize(evaluation_rows(todo))
    if summary:
        write_csv(folder / SUMMARY, summary)
        plot_curves(summary, folder / CURVES)
    return summary


def summarize(rows: list[dict]) -> list[dict]:
    """Mean and standard error over seeds of each group's k-th evaluation: return (``mean``,
    ``stderr``) and success rate (``success``, ``success_stderr``; NaN for envs without one). A group is
    an ``algo`` (a label), per ``env`` when the rows have one."""
    out = []
    for env, algo in dict.fromkeys((r.get("env"), r["algo"]) for r in rows):
        by_seed: dict[int, list[dict]] = {}
        for r in rows:
            if r["algo"] == algo and r.get("env") == env:
                by_seed.setdefault(r["seed"], []).append(r)
        for k in range(min(len(v) for v in by_seed.values())):
            returns, success = ([float(v[k][key]) for v in by_seed.values()] for key in ("eval_return", "eval_success"))
            out.append(dict(
                **({} if env is None else {"env": env}),
                algo=algo,
                steps=int(np.mean([v[k]["steps"] for v in by_seed.values()])),
                **dict(zip(("mean", "stderr"), mean_and_stderr(returns))),
                **dict(zip(("success", "success_stderr"), mean_and_stderr(success))),
                n_seeds=len(returns),
                wall_s=float(np.mean([float(v[k]["wall_s"]) for v in by_seed.values()])),
            ))  # fmt: skip
    return out


def mean_and_stderr(values: list[float]) -> tuple[float, float]:
    """Mean and standard error over seeds (0 for one seed; NaN for NaN values)."""
    values = np.asarray(values, dtype=float)
    return float(values.mean()), float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0


def plot_curves(summary: list[dict], path: Path, title: str | None = None) -> None:
    """Return curves (and success-rate curves where an env reports success) with one standard error;
    one row of panels per env (``title`` names a single unnamed env)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(dict.fromkeys(r.get("env", title) for r in summary))
    panels = [("mean", "stderr", "evaluation return")]
    if any(not math.isnan(float(r.get("success", math.nan))) for r in summary):
        panels.append(("success", "success_stderr", "evaluation success rate"))
    fig, axes = plt.subplots(len(envs), len(panels), figsize=(6 * len(panels), 4 * len(envs)), squeeze=False)
    for row, env in zip(axes, envs):
        in_env = [r for r in summary if r.get("env", title) == env]
        for ax, (key, err, label) in zip(row, panels):
            for algo in dict.fromkeys(r["algo"] for r in in_env):
                rs = [r for r in in_env if r["algo"] == algo]
                x = np.array([r["steps"] for r in rs])
                m = np.array([float(r.get(key, math.nan)) for r in rs])
                s = np.array([float(r.get(err, math.nan)) for r in rs])
                ax.plot(x, m, label=f"{algo} (n={rs[0]['n_seeds']})")
                ax.fill_between(x, m - s, m + s, alpha=0.25)
            ax.set(xlabel="env steps", ylabel=label, title=env)
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` (dicts with the same keys) as a CSV file, written atomically."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def read_summary(path: str | Path) -> list[dict]:
    """Rows of a ``summary.csv`` with their numeric fields parsed."""
    numbers = ("mean", "stderr", "success", "success_stderr", "wall_s")
    with open(path, newline="") as f:
        return [
            dict(r, steps=int(r["steps"]), n_seeds=int(r["n_seeds"]), **{k: float(r[k]) for k in numbers if k in r})
            for r in csv.DictReader(f)
        ]


class _CallableModule(types.ModuleType):
    """Makes ``marl_lookahead.sweep(spec)`` call :func:`sweep`: the package's ``sweep`` attribute is this
    module once it is imported, so the module itself is callable."""

    def __call__(self, *args: Any, **kwargs: Any) -> list[dict[str, Any]]:
        return sweep(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
