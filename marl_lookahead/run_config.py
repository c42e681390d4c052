"""Run configs: the keys of a run, their checks, the presets written as configs and ``--set``.

A run config is a flat dict: the run keys (:data:`RUN_KEYS`), every :class:`~marl_lookahead.Trainer`
argument (``algo``, ``n_envs``, ``critic_kwargs``, ``vec``: the env transport as a mapping of
:class:`~marl_lookahead.VecConfig` fields, ...) and ``ppo`` (the per-agent PPO arguments given to
:func:`~marl_lookahead.agent_models`). :mod:`marl_lookahead.runs` trains one in a run directory.
"""

from __future__ import annotations

import copy
import inspect
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import yaml

from marl_lookahead.envs.vec_config import nest_legacy_keys
from marl_lookahead.run_checks import MAX_SEED, MAX_STEPS, ValueCheckError, check_values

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
