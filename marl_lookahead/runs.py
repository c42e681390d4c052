"""Run directories for the command line (``marl-lookahead train`` / ``eval``): one run config
(:mod:`marl_lookahead.run_config`, whose names are importable from here too) trained in one folder.

A run directory ``runs/NAME/seed-S/`` holds ``config.yaml``,
the SB3 logs (``progress.csv``, tensorboard events), ``evaluations.csv`` (deterministic evaluations every
``eval_every`` steps and at the end), ``checkpoints/step-N/`` and ``final/``; every checkpoint is written
atomically with a manifest (:mod:`marl_lookahead.checkpoint`).

Resuming takes the newest checkpoint that verifies (moving the ones that do not to ``rejected/``,
with the reason printed), drops the ``progress.csv`` and ``evaluations.csv`` rows past it and continues. SIGINT or
SIGTERM during training finishes the iteration, writes a checkpoint and raises :class:`TrainingInterrupted`.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import yaml

from marl_lookahead.checkpoint import CheckpointError, clean_staging, verify_checkpoint
from marl_lookahead.run_config import (  # noqa: F401 -- the run config's names are runs' API too
    DEFAULT_EVAL_EPISODES,
    DEFAULT_KEEP,
    PAPER,
    RUN_KEYS,
    ConfigError,
    apply_set,
    known_keys,
    load_file,
    ppo_keys,
    preset_config,
    preset_lookahead,
    preset_regime,
    resize_rollout,
    resolve_ppo,
    trainer_keys,
    validate,
)
from marl_lookahead.run_folder import check_new_run, move_aside, writer_lock

CHECKPOINTS, FINAL, CONFIG, REJECTED = "checkpoints", "final", "config.yaml", "rejected"
PROGRESS, EVALUATIONS = "progress.csv", "evaluations.csv"
EVALUATION_COLUMNS = ("steps", "eval_return", "eval_success", "wall_s")
KEPT_ROWS = "progress.resume.csv"  # the rows a resume keeps, until they are back in progress.csv
STEP_COLUMN = "time/total_timesteps"


class TrainingInterrupted(Exception):
    """Training stopped by SIGINT/SIGTERM after writing a checkpoint.

    :ivar signum: the signal; ``run_dir``, ``checkpoint``: where to resume from.
    """

    def __init__(self, message: str, signum: int = signal.SIGINT, run_dir: str = "", checkpoint: str = "") -> None:
        super().__init__(message)
        self.signum, self.run_dir, self.checkpoint = signum, run_dir, checkpoint


# ---------------------------------------------------------------------- checkpoints of a run
def checkpoint_steps(path: Path) -> int:
    return int(json.loads((path / "trainer.json").read_text())["num_timesteps"])


def save_checkpoint(trainer: Any, path: str | Path, keep: int | None = None) -> Path:
    """``trainer.save``: ``path`` written atomically with a manifest, keeping the ``keep`` newest
    checkpoints next to it (:func:`~marl_lookahead.checkpoint.write_checkpoint`)."""
    return trainer.save(path, keep=keep)


def find_checkpoint(run_dir: str | Path) -> tuple[Path | None, list[tuple[Path, str]]]:
    """The newest checkpoint of a run dir that verifies (``final/``, else the last ``checkpoints/step-N``),
    and the newer ones that did not, with the reason. A checkpoint dir itself is verified as is."""
    run_dir = Path(run_dir)
    if (run_dir / "trainer.json").is_file():
        verify_checkpoint(run_dir)
        return run_dir, []
    steps = sorted((p for p in (run_dir / CHECKPOINTS).glob("step-*") if p.is_dir()), reverse=True)
    skipped = []
    for candidate in [run_dir / FINAL, *steps]:
        if not candidate.exists():
            continue
        try:
            verify_checkpoint(candidate)
            return candidate, skipped
        except CheckpointError as error:
            skipped.append((candidate, "; ".join(error.problems)))
    return None, skipped


def latest_checkpoint(run_dir: str | Path, echo: Callable[[str], None] | None = None) -> Path:
    """The newest checkpoint of a run dir that verifies (see :func:`find_checkpoint`); ``echo`` hears
    about each newer one skipped."""
    found, skipped = find_checkpoint(run_dir)
    for path, reason in skipped:
        if echo is not None:
            echo(f"skipping checkpoint {path}: {reason}")
    if found is None:
        reasons = "".join(f"; {path.name}: {reason}" for path, reason in skipped)
        raise ConfigError(
            f"{run_dir} holds no checkpoint that verifies (expected {FINAL}/ or "
            f"{CHECKPOINTS}/step-N/ with a manifest){reasons}"
        )
    return found


def _reject(run_dir: Path, checkpoint: Path) -> Path:
    """Move a checkpoint that failed verification to ``rejected/`` (kept for inspection, never loaded)."""
    target = run_dir / REJECTED / checkpoint.name
    target.parent.mkdir(exist_ok=True)
    k = 1
    while target.exists():
        target, k = run_dir / REJECTED / f"{checkpoint.name}-{k}", k + 1
    checkpoint.rename(target)
    return target


# ---------------------------------------------------------------------- the CSV log across resumes
def truncate_csv_log(run_dir: Path, steps: int) -> list[dict[str, str]]:
    """The complete rows of ``progress.csv`` up to ``steps`` env steps (the ones a resume keeps).

    Reads :data:`KEPT_ROWS` instead when an earlier resume died before putting its rows back. A last
    line without its newline (the process was killed while writing it) and rows whose field count or
    step does not parse are dropped.
    """
    path = run_dir / KEPT_ROWS if (run_dir / KEPT_ROWS).is_file() else run_dir / PROGRESS
    if not path.is_file():
        return []
    lines = path.read_text(errors="replace").splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines.pop()
    header, *records = list(csv.reader(lines)) or [[]]
    rows = [dict(zip(header, record)) for record in records if len(record) == len(header)]
    return [row for row in rows if (step := _row_step(row)) is not None and step <= steps]


def _row_step(row: dict[str, str]) -> int | None:
    try:
        return int(float(row[STEP_COLUMN]))
    except (KeyError, ValueError):
        return None


def _write_kept_rows(run_dir: Path, rows: list[dict[str, str]]) -> None:
    """Keep ``rows`` safe in :data:`KEPT_ROWS` (atomically) while a new logger truncates ``progress.csv``."""
    tmp = run_dir / f".{KEPT_ROWS}.tmp"
    with tmp.open("w", newline="") as handle:
        if rows:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    os.replace(tmp, run_dir / KEPT_ROWS)


def restore_csv_rows(trainer: Any, rows: list[dict[str, str]]) -> None:
    """Write the kept rows back through the trainer's fresh CSV logger (SB3 truncates the file on open)."""
    from stable_baselines3.common.logger import CSVOutputFormat

    if not rows:
        return
    for fmt in trainer.logger.output_formats:
        if isinstance(fmt, CSVOutputFormat):
            fmt.keys = list(rows[0])
            writer = csv.DictWriter(fmt.file, fieldnames=fmt.keys)
            writer.writeheader()
            writer.writerows(rows)
            fmt.file.flush()


# ---------------------------------------------------------------------- stopping on signals
class StopSignals:
    """While active (a context manager), SIGINT and SIGTERM only set :attr:`signum`: the training loop
    stops after its current iteration. A second Ctrl-C raises ``KeyboardInterrupt`` at once.

    :param on_first: called with the first signal's number (inside the handler: keep it to
        async-signal-safe work such as ``os.kill``).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_first: Callable[[int], None] | None = None) -> None:
        self.signum: int | None = None
        self._on_first = on_first
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():  # handlers can only be set there
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc: Any) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def _handle(self, signum: int, _frame: Any) -> None:
        if signum == signal.SIGINT and self.signum == signal.SIGINT:
            raise KeyboardInterrupt
        if self.signum is None:
            self.signum = signum
            if self._on_first is not None:
                self._on_first(signum)


# ---------------------------------------------------------------------- training one run dir
OnCheckpoint = Callable[[Path, dict[str, Any]], None]


def train_run(
    config: Mapping[str, Any],
    run_dir: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    trust_pickle: bool = False,
    progress_bar: bool | None = True,
    echo: Callable[[str], None] = print,
    on_checkpoint: OnCheckpoint | None = None,
) -> dict[str, Any]:
    """Train (or resume) one seed in ``run_dir``; returns ``{"run_dir", "steps", "evaluation"}``.

    Every ``eval_every`` steps (at the first iteration end past each multiple) and at the end the
    policies play ``eval_episodes`` deterministic episodes; each evaluation is a row of
    ``evaluations.csv`` (:data:`EVALUATION_COLUMNS`; ``wall_s``: training seconds so far, evaluations
    excluded, summed over resumes). ``on_checkpoint(path, metrics)`` runs after every checkpoint written
    (``final/`` included) with ``metrics = {"steps", "eval_return", "eval_success"}`` of the newest
    evaluation (NaN before the first); a sweep reports its trials' checkpoints through it.
    A run resumed once ``final/`` and its evaluation exist returns them without training or writing.

    The run holds ``run_dir``'s writer lock throughout (:func:`~marl_lookahead.run_folder.writer_lock`).
    A new run (``resume=False``) is refused in a folder that holds a run, unless ``overwrite``: then
    the old run is moved aside first (:func:`~marl_lookahead.run_folder.move_aside`; ``echo`` says where).

    ``progress_bar``: True shows a bar, False SB3's stdout tables, None neither (the logs go to files).
    ``trust_pickle``: resume a checkpoint written without ``agents.json`` by unpickling its SB3 zips.

    :raises TrainingInterrupted: after SIGINT/SIGTERM, once the checkpoint is written.
    :raises RunExistsError: a new run in a folder with a run, without ``overwrite``.
    :raises RunFolderBusyError: another process is writing ``run_dir``.
    """
    run_dir = Path(run_dir)
    if resume and (done := finished_result(run_dir)) is not None:
        return done
    if not resume:
        config = validate(config)
        if not overwrite:
            check_new_run(run_dir)
    if resume and not run_dir.is_dir():
        raise ConfigError(f"cannot resume {run_dir}: it does not exist")
    if resume and (run_dir / "trainer.json").is_file():
        raise ConfigError(f"{run_dir} is a checkpoint, not a run dir: resume the run dir that holds it")
    run_dir.mkdir(parents=True, exist_ok=True)
    formats = ("stdout", "csv", "tensorboard") if progress_bar is False else ("csv", "tensorboard")
    with writer_lock(run_dir):
        if resume:
            config, trainer = _resume(run_dir, formats, echo, trust_pickle)
        else:
            if overwrite and (moved := move_aside(run_dir)) is not None:
                echo(f"--overwrite: moved the old run in {run_dir} to {moved}")
            check_new_run(run_dir)  # again, now that this process holds the lock
            (run_dir / CONFIG).write_text(yaml.safe_dump(dict(config), sort_keys=False))
            write_evaluations(run_dir, [])
            trainer = _new_trainer(config, run_dir, formats)
        return _train(trainer, config, run_dir, echo, on_checkpoint, progress_bar)


def _train(
    trainer: Any,
    config: Mapping[str, Any],
    run_dir: Path,
    echo: Callable[[str], None],
    on_checkpoint: OnCheckpoint | None,
    progress_bar: bool | None,
) -> dict[str, Any]:
    """:func:`train_run` once the trainer is built: learn to ``steps`` with checkpoints, then ``final/``."""
    steps = int(config["steps"])
    with trainer, StopSignals() as stop:
        checkpointer = _Checkpointer(trainer, run_dir, config, stop, echo, on_checkpoint)
        if trainer.num_timesteps < steps:
            trainer.learn(steps - trainer.num_timesteps, callback=checkpointer, progress_bar=bool(progress_bar))
        if trainer.num_timesteps < steps:  # stopped by a signal
            path = checkpointer.save()
            raise TrainingInterrupted(
                f"training stopped by {signal.Signals(stop.signum).name} at step {trainer.num_timesteps} of "
                f"{steps}; checkpoint {path}; resume with: marl-lookahead train --resume {run_dir}",
                stop.signum,
                str(run_dir),
                str(path),
            )
        evaluation = checkpointer.evaluate()
        checkpointer.save(run_dir / FINAL)
    return {"run_dir": str(run_dir), "steps": trainer.num_timesteps, "evaluation": evaluation}


def finished_result(run_dir: str | Path) -> dict[str, Any] | None:
    """The result of a finished run dir (``final/`` verifies, its evaluation is in ``evaluations.csv``
    and it reached the config's ``steps``), else None."""
    run_dir = Path(run_dir)
    try:
        verify_checkpoint(run_dir / FINAL)
        steps = checkpoint_steps(run_dir / FINAL)
        target = int(yaml.safe_load((run_dir / CONFIG).read_text())["steps"])
    except (CheckpointError, OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return None
    rows = [r for r in read_evaluations(run_dir) if r["steps"] == steps and "returns" in r]
    if steps < target or not rows:
        return None
    return {"run_dir": str(run_dir), "steps": steps, "evaluation": json.loads(rows[-1]["returns"])}


def read_evaluations(run_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of a run dir's ``evaluations.csv`` with ``steps`` as int and the numbers as floats
    (``returns`` stays the JSON text of the full evaluation); [] when there is none."""
    path = Path(run_dir) / EVALUATIONS
    if not path.is_file():
        return []
    with path.open(newline="") as handle:
        return [
            dict(row, steps=int(row["steps"]), **{k: float(row[k]) for k in EVALUATION_COLUMNS[1:]})
            for row in csv.DictReader(handle)
        ]


def write_evaluations(run_dir: Path, rows: list[dict[str, Any]]) -> None:
    """Write ``evaluations.csv`` atomically (header only for no rows)."""
    tmp = run_dir / f".{EVALUATIONS}.tmp"
    with tmp.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[*EVALUATION_COLUMNS, "returns"])
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, run_dir / EVALUATIONS)


def _new_trainer(config: Mapping[str, Any], run_dir: Path, formats: tuple[str, ...]) -> Any:
    import marl_lookahead as ml

    trainer_kwargs = {k: v for k, v in config.items() if k not in RUN_KEYS}
    models = ml.agent_models(config["env"], seed=config.get("seed"), **resolve_ppo(config.get("ppo", {})))
    return ml.Trainer(
        config["env"], models, seed=config.get("seed"), log_dir=str(run_dir), log_formats=formats, **trainer_kwargs
    )


def _resume(
    run_dir: Path, formats: tuple[str, ...], echo: Callable[[str], None], trust_pickle: bool = False
) -> tuple[dict[str, Any], Any]:
    """Config and trainer of a run dir at its newest good checkpoint (or at step 0 when it has none)."""
    import marl_lookahead as ml

    for folder in (run_dir, run_dir / CHECKPOINTS):
        for action in clean_staging(folder) if folder.is_dir() else []:
            echo(action)
    checkpoint, skipped = find_checkpoint(run_dir)
    for path, reason in skipped:
        echo(f"skipping checkpoint {path}: {reason}; moved to {_reject(run_dir, path)}")
    if checkpoint is None and not (run_dir / CONFIG).is_file():
        raise ConfigError(
            f"{run_dir} holds no checkpoint that verifies (expected {FINAL}/ or "
            f"{CHECKPOINTS}/step-N/ with a manifest) and no {CONFIG} to start again from"
        )
    config = validate(yaml.safe_load((run_dir / CONFIG).read_text()))
    done = 0 if checkpoint is None else checkpoint_steps(checkpoint)
    kept = truncate_csv_log(run_dir, done)
    _write_kept_rows(run_dir, kept)
    write_evaluations(run_dir, [r for r in read_evaluations(run_dir) if r["steps"] <= done])
    if checkpoint is None:
        echo(f"{run_dir} has no checkpoint that verifies: starting again from step 0")
        trainer = _new_trainer(config, run_dir, formats)
    else:
        echo(f"resuming from {checkpoint} at step {done}")
        trainer = ml.Trainer.load(checkpoint, log_dir=str(run_dir), log_formats=formats, trust_pickle=trust_pickle)
    restore_csv_rows(trainer, kept)
    (run_dir / KEPT_ROWS).unlink()
    return config, trainer


class _Checkpointer:
    """The learn callback (run once per iteration): an evaluation every ``eval_every`` steps, then a
    checkpoint every ``checkpoint_every`` steps, keeping ``keep_checkpoints``; returns False (stop)
    once a stop signal came."""

    def __init__(
        self,
        trainer: Any,
        run_dir: Path,
        config: Mapping[str, Any],
        stop: StopSignals,
        echo: Callable[[str], None],
        on_checkpoint: OnCheckpoint | None = None,
    ) -> None:
        self.trainer, self.run_dir, self.stop, self.echo = trainer, run_dir, stop, echo
        self.every = int(config.get("checkpoint_every") or 0)
        self.eval_every = int(config.get("eval_every") or 0)
        self.eval_episodes = int(config.get("eval_episodes") or DEFAULT_EVAL_EPISODES)
        self.keep = config.get("keep_checkpoints", DEFAULT_KEEP)
        self.next = _next_multiple(trainer.num_timesteps, self.every)
        self.next_eval = _next_multiple(trainer.num_timesteps, self.eval_every)
        self.on_checkpoint = on_checkpoint
        self.saved_at: int | None = None
        self.evaluations = read_evaluations(run_dir)
        self.wall_s = self.evaluations[-1]["wall_s"] if self.evaluations else 0.0
        self.tic = time.perf_counter()

    def __call__(self, _locals: dict, _globals: dict) -> bool:
        steps = self.trainer.num_timesteps
        if self.next_eval is not None and steps >= self.next_eval:
            self.evaluate()
            self.next_eval = _next_multiple(steps, self.eval_every)
        if self.next is not None and steps >= self.next:
            self.save()
            self.next = _next_multiple(steps, self.every)
        if self.stop.signum is not None:
            self.echo(f"{signal.Signals(self.stop.signum).name} received: writing a checkpoint and stopping")
        return self.stop.signum is None

    def evaluate(self) -> dict[str, Any]:
        """The evaluation of the current step, appended to ``evaluations.csv`` (unless it already is)."""
        steps = self.trainer.num_timesteps
        if self.evaluations and self.evaluations[-1]["steps"] == steps:
            return json.loads(self.evaluations[-1]["returns"])
        now = time.perf_counter()
        self.wall_s += now - self.tic
        result = self.trainer.evaluate(n_episodes=self.eval_episodes, deterministic=True)
        self.evaluations.append(
            dict(
                steps=steps,
                eval_return=result["mean_return"],
                eval_success=result.get("success_rate", math.nan),
                wall_s=round(self.wall_s, 3),
                returns=json.dumps(result),
            )
        )
        write_evaluations(self.run_dir, self.evaluations)
        self.tic = time.perf_counter()  # evaluations are not training time
        return result

    def save(self, path: Path | None = None) -> Path:
        """The checkpoint of the current step at ``path`` (default ``checkpoints/step-N``; written
        unless it already was), then ``on_checkpoint``."""
        steps = self.trainer.num_timesteps
        final = path is not None
        path = path or self.run_dir / CHECKPOINTS / f"step-{steps:010d}"
        if final or self.saved_at != steps:
            save_checkpoint(self.trainer, path, None if final else self.keep)
            self.saved_at = None if final else steps
            if self.on_checkpoint is not None:
                last = self.evaluations[-1] if self.evaluations else {}
                self.on_checkpoint(
                    path,
                    {
                        "steps": steps,
                        "eval_return": last.get("eval_return", math.nan),
                        "eval_success": last.get("eval_success", math.nan),
                    },
                )
        return path


def _next_multiple(steps: int, every: int) -> int | None:
    return (steps // every + 1) * every if every else None
