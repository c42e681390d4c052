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

import multiprocessing
import os
import shutil
import signal
import sys
import types
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml

from marl_lookahead import runs
from marl_lookahead.optional import init_ray
from marl_lookahead.sweep_spec import (  # noqa: F401 -- the spec's and the summary's names are sweep's API too
    BACKENDS,
    BASE_ALGOS,
    EXECUTION_KEYS,
    MAX_TRIALS,
    SPEC_KEYS,
    SweepSpecError,
    Trial,
    check_spec,
    load_spec,
    parse_kind,
    sweep_dir,
    trials,
)
from marl_lookahead.sweep_summary import (  # noqa: F401
    CURVES,
    SUMMARY,
    evaluation_rows,
    mean_and_stderr,
    plot_curves,
    read_summary,
    summarize,
    write_csv,
    write_summary,
)

SPEC_FILE, TUNE_DIR, TRIAL_LOG = "spec.yaml", "tune", "trial.log"


class SweepError(RuntimeError):
    """Some trials failed after all their restarts; the others finished and are summarized.

    :ivar failed: ``{run_dir: error text}``.
    """

    def __init__(self, message: str, failed: dict[str, str]) -> None:
        super().__init__(message)
        self.failed = failed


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


class _CallableModule(types.ModuleType):
    """Makes ``marl_lookahead.sweep(spec)`` call :func:`sweep`: the package's ``sweep`` attribute is this
    module once it is imported, so the module itself is callable."""

    def __call__(self, *args: Any, **kwargs: Any) -> list[dict[str, Any]]:
        return sweep(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
