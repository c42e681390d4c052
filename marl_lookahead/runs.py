"""Run configs and run directories for the command line (``marl-lookahead train`` / ``eval``).

A run config is a flat dict: the run keys below, every :class:`~marl_lookahead.Trainer` argument
(``algo``, ``n_envs``, ``critic_kwargs``, ...) and ``ppo`` (the per-agent PPO arguments given to
:func:`~marl_lookahead.agent_models`). A run directory ``runs/NAME/seed-S/`` holds ``config.yaml``,
the SB3 logs (``progress.csv``, tensorboard events), ``checkpoints/step-N/`` and ``final/``.
"""

from __future__ import annotations

import copy
import csv
import inspect
import json
from pathlib import Path
from typing import Any, Callable, Mapping

import yaml

RUN_KEYS = {
    "env": "registered env id",
    "steps": "env steps to train (total, counting resumed ones)",
    "seed": "seed of the run (envs, weights, sampling)",
    "checkpoint_every": "env steps between checkpoints (0: only the final one)",
    "ppo": "per-agent PPO arguments (learning_rate, n_epochs, clip_range, policy_kwargs, ...)",
}
# Trainer arguments the command line owns: it builds the models and places the logs itself.
_NOT_CONFIGURABLE = {"self", "env", "models", "log_dir", "log_formats"}
CHECKPOINTS, FINAL, CONFIG = "checkpoints", "final", "config.yaml"


class ConfigError(ValueError):
    """A run config that cannot be used (unknown key, unreadable file, bad value)."""


def trainer_keys() -> list[str]:
    from marl_lookahead.algos import Trainer

    return [k for k in inspect.signature(Trainer.__init__).parameters if k not in _NOT_CONFIGURABLE]


def ppo_keys() -> list[str]:
    from stable_baselines3 import PPO

    return [k for k in inspect.signature(PPO.__init__).parameters if k not in {"self", "policy", "env"}]


def known_keys() -> list[str]:
    return sorted({*RUN_KEYS, *trainer_keys()})


def validate(config: Mapping[str, Any]) -> dict[str, Any]:
    """Check every key; unknown ones raise :class:`ConfigError` listing the known keys."""
    if not isinstance(config, Mapping):
        raise ConfigError(f"a run config must be a mapping of keys to values, got {type(config).__name__}")
    unknown = sorted(str(k) for k in config if k not in known_keys())
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown}; known keys: {', '.join(known_keys())}")
    ppo = config.get("ppo", {}) or {}
    if not isinstance(ppo, Mapping):
        raise ConfigError(f"config key 'ppo' must be a mapping, got {ppo!r}")
    bad_ppo = sorted(str(k) for k in ppo if k not in ppo_keys())
    if bad_ppo:
        raise ConfigError(f"unknown ppo key(s) {bad_ppo}; known ppo keys: {', '.join(ppo_keys())}")
    return {**copy.deepcopy(dict(config)), "ppo": copy.deepcopy(dict(ppo))}


def load_file(path: str | Path) -> dict[str, Any]:
    """Read and validate a YAML run config."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ConfigError(f"cannot read config file {path}: {error}") from None
    return validate(data or {})


def preset_config(env_id: str, algo: str) -> dict[str, Any]:
    """The paper preset of ``env_id`` as a flat run config (activations written as names)."""
    from marl_lookahead.algos import presets

    preset = presets(env_id, algo=algo)
    config = {**preset["trainer"], "ppo": preset["ppo"]}
    policy_kwargs = config["ppo"].get("policy_kwargs", {})
    if isinstance(policy_kwargs.get("activation_fn"), type):
        policy_kwargs["activation_fn"] = policy_kwargs["activation_fn"].__name__.lower()
    return config


def apply_set(config: dict[str, Any], assignment: str) -> None:
    """Apply one ``--set key=value`` (``value`` is YAML; dotted keys reach into dicts: ``ppo.n_epochs=10``)."""
    key, sep, raw = assignment.partition("=")
    if not sep or not key:
        raise ConfigError(f"--set takes key=value, got {assignment!r}")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as error:
        raise ConfigError(f"--set {key}: cannot parse value {raw!r}: {error}") from None
    *parents, leaf = key.split(".")
    target = config
    for part in parents:
        target = target.setdefault(part, {})
        if not isinstance(target, dict):
            raise ConfigError(f"--set {key}: {part!r} is not a mapping")
    target[leaf] = value
    validate(config)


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


def checkpoint_steps(path: Path) -> int:
    return int(json.loads((path / "trainer.json").read_text())["num_timesteps"])


def latest_checkpoint(run_dir: str | Path) -> Path:
    """The newest checkpoint of a run dir (``final/`` or the largest ``checkpoints/step-N``)."""
    run_dir = Path(run_dir)
    if (run_dir / "trainer.json").is_file():
        return run_dir
    candidates = [run_dir / FINAL] + sorted((run_dir / CHECKPOINTS).glob("step-*"))
    found = [c for c in candidates if (c / "trainer.json").is_file()]
    if not found:
        raise ConfigError(f"{run_dir} holds no checkpoint (expected {FINAL}/ or {CHECKPOINTS}/step-N/)")
    return max(found, key=checkpoint_steps)


def truncate_csv_log(run_dir: Path, steps: int) -> list[dict[str, str]]:
    """Rows of ``progress.csv`` up to ``steps`` env steps (the ones a resume keeps)."""
    path = run_dir / "progress.csv"
    if not path.is_file():
        return []
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    return [row for row in rows if row.get("time/total_timesteps") and int(float(row["time/total_timesteps"])) <= steps]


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


def train_run(config: Mapping[str, Any], run_dir: str | Path, *, resume: bool = False,
              progress_bar: bool = True, echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Train (or resume) one seed in ``run_dir``; returns ``{"run_dir", "steps", "evaluation"}``."""
    import marl_lookahead as ml

    run_dir = Path(run_dir)
    formats = ("stdout", "csv", "tensorboard") if progress_bar is False else ("csv", "tensorboard")
    if resume:
        checkpoint = latest_checkpoint(run_dir)
        done = checkpoint_steps(checkpoint)
        config = validate(yaml.safe_load((run_dir / CONFIG).read_text()))
        echo(f"resuming from {checkpoint} at step {done}")
        kept = truncate_csv_log(run_dir, done)
        trainer = ml.Trainer.load(checkpoint, log_dir=str(run_dir), log_formats=formats)
        restore_csv_rows(trainer, kept)
    else:
        config = validate(config)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / CONFIG).write_text(yaml.safe_dump(dict(config), sort_keys=False))
        trainer_kwargs = {k: v for k, v in config.items() if k not in RUN_KEYS}
        models = ml.agent_models(config["env"], seed=config.get("seed"), **resolve_ppo(config.get("ppo", {})))
        trainer = ml.Trainer(config["env"], models, seed=config.get("seed"), log_dir=str(run_dir),
                             log_formats=formats, **trainer_kwargs)
    with trainer:
        remaining = int(config["steps"]) - trainer.num_timesteps
        if remaining > 0:
            trainer.learn(remaining, callback=_checkpointer(trainer, run_dir, config), progress_bar=progress_bar)
        trainer.save(run_dir / FINAL)
        evaluation = trainer.evaluate(n_episodes=5, deterministic=True)
    return {"run_dir": str(run_dir), "steps": trainer.num_timesteps, "evaluation": evaluation}


def _checkpointer(trainer: Any, run_dir: Path, config: Mapping[str, Any]) -> Callable:
    every = int(config.get("checkpoint_every") or 0)
    next_step = [(trainer.num_timesteps // every + 1) * every if every else None]

    def on_iteration(_locals: dict, _globals: dict) -> bool:
        if next_step[0] is not None and trainer.num_timesteps >= next_step[0]:
            trainer.save(run_dir / CHECKPOINTS / f"step-{trainer.num_timesteps:010d}")
            next_step[0] = (trainer.num_timesteps // every + 1) * every
        return True

    return on_iteration
