"""Run configs and run directories for the command line (``marl-lookahead train`` / ``eval``).

A run config is a flat dict: the run keys below, every :class:`~marl_lookahead.Trainer` argument
(``algo``, ``n_envs``, ``critic_kwargs``, ``vec``: the env transport as a mapping of
:class:`~marl_lookahead.VecConfig` fields, ...) and ``ppo`` (the per-agent PPO arguments given to
:func:`~marl_lookahead.agent_models`). A run directory ``runs/NAME/seed-S/`` holds ``config.yaml``,
the SB3 logs (``progress.csv``, tensorboard events), ``evaluations.csv`` (deterministic evaluations every
``eval_every`` steps and at the end), ``checkpoints/step-N/`` and ``final/``; every checkpoint is written
atomically with a manifest (:mod:`marl_lookahead.checkpoint`).

Resuming takes the newest checkpoint that verifies (moving the ones that do not to ``rejected/``,
with the reason printed), drops the ``progress.csv`` and ``evaluations.csv`` rows past it and continues. SIGINT or
SIGTERM during training finishes the iteration, writes a checkpoint and raises :class:`TrainingInterrupted`.
"""

from __future__ import annotations

import copy
import csv
import inspect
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
from marl_lookahead.envs.vec_config import nest_legacy_keys
from marl_lookahead.run_checks import MAX_SEED, MAX_STEPS, ValueCheckError, check_values
from marl_lookahead.run_folder import check_new_run, move_aside, writer_lock

RUN_KEYS = {
    "env": "registered env id",
    "steps": "env steps to train (total, counting resumed ones)",
    "seed": "seed of the run (envs, weights, sampling)",
    "checkpoint_every": "env steps between checkpoints (0: only the final one)",
    "keep_checkpoints": "newest periodic checkpoints kept (default 3; null keeps all)",
    "eval_every": "env steps between evaluations written to evaluations.csv (0: only the final one)",
    "eval_episodes": "episodes of each evaluation (deterministic policies; default 5)",
    "ppo": "per-agent PPO arguments (learning_rate, n_epochs, clip_range, policy_kwargs, ...)",
}
# Allowed values of the run keys: (test, description).
_RUN_VALUES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "env": (lambda v: isinstance(v, str), "a registered env id (str)"),
    "steps": (lambda v: _is_int(v) and 1 <= v <= MAX_STEPS, f"an integer in [1, {MAX_STEPS}]"),
    "seed": (lambda v: v is None or _is_int(v) and 0 <= v <= MAX_SEED, f"an integer in [0, {MAX_SEED}] or null"),
    "checkpoint_every": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "keep_checkpoints": (lambda v: v is None or _is_int(v) and v >= 1, "a positive integer or null (keep all)"),
    "eval_every": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "eval_episodes": (lambda v: _is_int(v) and v >= 1, "a positive integer"),
}
DEFAULT_KEEP = 3
DEFAULT_EVAL_EPISODES = 5
# Trainer arguments the command line owns: it builds the models and places the logs itself.
_NOT_CONFIGURABLE = {"self", "env", "models", "log_dir", "log_formats"}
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


class ConfigError(ValueError):
    """A run config that cannot be used (unknown key, unreadable file, bad value)."""


def trainer_keys() -> list[str]:
    from marl_lookahead.algos import Trainer

    return [k for k in inspect.signature(Trainer.__init__).parameters if k not in _NOT_CONFIGURABLE]


def ppo_keys() -> list[str]:
    from stable_baselines3 import PPO

    owned = {"self", "policy", "env", "seed", "device"}  # set per agent by agent_models
    parameters = inspect.signature(PPO.__init__).parameters
    return [k for k in parameters if k not in owned and not k.startswith("_")]


def known_keys() -> list[str]:
    return sorted({*RUN_KEYS, *trainer_keys()})


def validate(config: Mapping[str, Any]) -> dict[str, Any]:
    """Check every key, the run keys' values and the values SB3, the envs and the lookahead would
    only fail on later (:func:`~marl_lookahead.run_checks.check_values`); anything wrong raises
    :class:`ConfigError` (listing the known keys, or the allowed values)."""
    if not isinstance(config, Mapping):
        raise ConfigError(f"a run config must be a mapping of keys to values, got {type(config).__name__}")
    try:  # the transport's flat keys of older versions (vec_backend, step_timeout, ...) go under vec
        config = nest_legacy_keys(config)
    except ValueError as error:
        raise ConfigError(str(error)) from None
    unknown = sorted(str(k) for k in config if k not in known_keys())
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown}; known keys: {', '.join(known_keys())}")
    for key, (allowed, description) in _RUN_VALUES.items():
        if key in config and not allowed(config[key]):
            raise ConfigError(f"config key {key!r} must be {description}, got {config[key]!r}")
    ppo = {} if config.get("ppo") is None else config["ppo"]
    if not isinstance(ppo, Mapping):
        raise ConfigError(f"config key 'ppo' must be a mapping, got {ppo!r}")
    bad_ppo = sorted(str(k) for k in ppo if k not in ppo_keys())
    if bad_ppo:
        raise ConfigError(f"unknown ppo key(s) {bad_ppo}; known ppo keys: {', '.join(ppo_keys())}")
    try:
        check_values(config)
    except ValueCheckError as error:
        raise ConfigError(str(error)) from None
    return {**copy.deepcopy(dict(config)), "ppo": copy.deepcopy(dict(ppo))}


def load_file(path: str | Path) -> dict[str, Any]:
    """Read and validate a YAML run config; an unreadable or invalid file raises :class:`ConfigError`."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise ConfigError(f"cannot read config file {path}: {error}") from None
    return validate({} if data is None else data)


PAPER = "paper"  # the preset name of a task's reference hyperparameters: its default regime


def preset_config(env_id: str, algo: str, preset: str = PAPER) -> dict[str, Any]:
    """The preset of ``env_id`` as a flat run config (activations written as names).

    :param preset: ``"paper"``: the reference hyperparameters (the task's default regime, see
        :func:`~marl_lookahead.algos.presets.presets`: grl2 on HalfCheetah 2x3, harl on the other
        MA-MuJoCo tasks), or one of the task's regimes (``"harl"``, ``"grl2"``).
    """
    from marl_lookahead.algos import presets

    cfg = presets(env_id, algo=algo, regime=preset_regime(env_id, preset))
    config = {**cfg["trainer"], "ppo": cfg["ppo"]}
    policy_kwargs = config["ppo"].get("policy_kwargs", {})
    if isinstance(policy_kwargs.get("activation_fn"), type):
        policy_kwargs["activation_fn"] = policy_kwargs["activation_fn"].__name__.lower()
    return config


def resize_rollout(config: Mapping[str, Any], n_envs: int, n_steps: int) -> dict[str, Any]:
    """A copy of the flat run config ``config`` (e.g. :func:`preset_config`'s) with iterations of
    ``n_envs x n_steps`` env steps, the agents' and the critic's ``batch_size`` scaled so each keeps its
    number of minibatches per epoch (HalfCheetah 2x3's default grl2: 40, so 2000-step iterations get
    ``batch_size`` 50; harl: one minibatch of the whole iteration). A critic without a ``batch_size``
    keeps the agents' (the Trainer's default)."""
    old_rollout = config["n_envs"] * config["ppo"]["n_steps"]
    new_rollout = n_envs * n_steps
    resized = copy.deepcopy(dict(config))
    resized["n_envs"] = n_envs
    resized["ppo"]["n_steps"] = n_steps
    for part in (resized["ppo"], resized.get("critic_kwargs", {})):
        if "batch_size" in part:
            minibatches = max(1, old_rollout // part["batch_size"])
            if new_rollout < minibatches:
                raise ValueError(
                    f"n_envs * n_steps = {n_envs} * {n_steps} = {new_rollout} steps is too few for the "
                    f"config's {minibatches} minibatches per epoch: use at least {minibatches}"
                )
            part["batch_size"] = new_rollout // minibatches
    return resized


def preset_lookahead(env_id: str, preset: str = PAPER, **overrides: Any) -> dict[str, Any]:
    """Every field of ``LookaheadConfig.for_env(env_id, regime=..., **overrides)`` for the run config's
    ``lookahead`` key: the lookahead part of the same ``preset`` as :func:`preset_config`, written out
    in full (``lookahead: true`` would mean the task's default regime). A bad override raises
    :class:`ConfigError`."""
    from marl_lookahead.algos import LookaheadConfig

    regime = preset_regime(env_id, preset)
    try:
        return LookaheadConfig.for_env(env_id, regime=regime, **overrides).to_dict()
    except (TypeError, ValueError) as error:
        raise ConfigError(f"lookahead: {error}") from None


def preset_regime(env_id: str, preset: str) -> str | None:
    """The ``regime`` of :func:`~marl_lookahead.algos.presets.presets` that the preset name ``preset``
    stands for (``"paper"``: None, the task's default); a name the task lacks raises :class:`ConfigError`
    listing its names, an env without a preset ``ValueError``."""
    from marl_lookahead.algos.presets import default_regime, preset_regimes

    allowed = preset_regimes(env_id)
    if preset != PAPER and preset not in allowed:
        default = default_regime(env_id)
        paper = f"{PAPER!r} (its reference hyperparameters" + (f", regime {default!r})" if default else ")")
        others = f" or one of its regimes {allowed}" if allowed else ""
        raise ConfigError(f"preset={preset!r} is not allowed for {env_id}; use {paper}{others}")
    return None if preset == PAPER else preset


def apply_set(config: dict[str, Any], assignment: str) -> None:
    """Apply one ``--set key=value`` (``value`` is YAML; dotted keys reach into dicts: ``ppo.n_epochs=10``).

    A bad assignment raises :class:`ConfigError` and leaves ``config`` unchanged."""
    key, sep, raw = assignment.partition("=")
    if not sep or not key:
        raise ConfigError(f"--set takes key=value, got {assignment!r}")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as error:
        raise ConfigError(f"--set {key}: cannot parse value {raw!r}: {error}") from None
    *parents, leaf = key.split(".")
    updated = copy.deepcopy(config)
    target = updated
    for part in parents:
        target = target.setdefault(part, {})
        if not isinstance(target, dict):
            raise ConfigError(f"--set {key}: {part!r} is not a mapping")
    target[leaf] = value
    validate(updated)
    config.clear()
    config.update(updated)


def resolve_ppo(ppo: Mapping[str, Any]) -> dict[str, Any]:
    """PPO arguments with activation names (``"relu"``, ``"tanh"``, ...) turned into torch classes."""
    from torch import nn

    ppo = copy.deepcopy(dict(ppo))
    policy_kwargs = ppo.get("policy_kwargs") or {}
    name = policy_kwargs.get("activation_fn")
    if isinstance(name, str):
        modules = {k.lower(): v for k, v in vars(nn).items() if isinstance(v, type) and issubclass(v, nn.Module)}
        if name.lower() not in modules:
            raise ConfigError(f"ppo.policy_kwargs.activation_fn={name!r} is not a torch.nn module name")
        policy_kwargs["activation_fn"] = modules[name.lower()]
    return ppo


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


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
