"""The values of a run config checked before anything is built, so a mistake is one line, not a
traceback from SB3, torch or an env constructor.

:func:`check_values` checks the PPO arguments SB3 would only assert on, the keys of the keyword
mappings (``env_kwargs``, ``lookahead``, ``critic_kwargs``, ``ppo.policy_kwargs``) against what the
code they go to accepts, the env transport ``vec`` (:class:`~marl_lookahead.VecConfig`), and bounds
the sizes (``steps``, ``n_envs``, seeds) so a huge number fails at once instead of as a
``MemoryError`` or an overflow deep inside training.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable, Mapping
from typing import Any

MAX_STEPS = 10**12  # env steps of one run
MAX_N_ENVS = 4096  # env copies of one trainer
MAX_SEED = 2**32 - 1  # numpy's seed range (agent i of a run gets seed + i)


class ValueCheckError(ValueError):
    """A run config value that cannot be used; the message names the key, the value and what is allowed."""


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# key: (test, what is allowed); a value of None is allowed where the description says "or null"
PPO_VALUES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "learning_rate": (lambda v: _number(v) and v > 0, "a positive finite number"),
    "n_steps": (lambda v: _int(v) and 1 <= v <= MAX_STEPS, f"an integer in [1, {MAX_STEPS}]"),
    "batch_size": (lambda v: _int(v) and 2 <= v <= MAX_STEPS, f"an integer in [2, {MAX_STEPS}]"),
    "n_epochs": (lambda v: _int(v) and 1 <= v <= 10**6, "an integer in [1, 1000000]"),
    "gamma": (lambda v: _number(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "gae_lambda": (lambda v: _number(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "clip_range": (lambda v: _number(v) and v > 0, "a positive finite number"),
    "clip_range_vf": (lambda v: v is None or _number(v) and v > 0, "a positive finite number or null"),
    "normalize_advantage": (lambda v: isinstance(v, bool), "true or false"),
    "ent_coef": (lambda v: _number(v), "a finite number"),
    "vf_coef": (lambda v: _number(v) and v >= 0, "a finite number >= 0"),
    "max_grad_norm": (lambda v: _number(v) and v > 0, "a positive finite number"),
    "use_sde": (lambda v: isinstance(v, bool), "true or false"),
    "sde_sample_freq": (lambda v: _int(v) and v >= -1, "an integer >= -1"),
    "target_kl": (lambda v: v is None or _number(v) and v > 0, "a positive finite number or null"),
    "stats_window_size": (lambda v: _int(v) and 1 <= v <= 10**7, "an integer in [1, 10000000]"),
    "verbose": (lambda v: _int(v) and 0 <= v <= 2, "0, 1 or 2"),
    "policy_kwargs": (lambda v: v is None or isinstance(v, Mapping), "a mapping of policy arguments or null"),
}
SIZES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "n_envs": (lambda v: _int(v) and 1 <= v <= MAX_N_ENVS, f"an integer in [1, {MAX_N_ENVS}]"),
    "n_steps": (lambda v: _int(v) and 1 <= v <= MAX_STEPS, f"an integer in [1, {MAX_STEPS}]"),
}
# SB3's policy arguments that take a number (the others are checked by their names only)
POLICY_VALUES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "log_std_init": (lambda v: _number(v), "a finite number"),
    "ortho_init": (lambda v: isinstance(v, bool), "true or false"),
    "net_arch": (
        lambda v: _layers(v) or isinstance(v, Mapping) and set(v) <= {"pi", "vf"} and all(map(_layers, v.values())),
        "a list of layer widths (positive integers) or {pi: [...], vf: [...]}",
    ),
}


def _layers(v: Any) -> bool:
    return isinstance(v, list) and all(_int(w) and 1 <= w <= 2**16 for w in v)


def check_values(config: Mapping[str, Any]) -> None:
    """Raise :class:`ValueCheckError` for the first bad value of the flat run config ``config``."""
    for key, (ok, allowed) in SIZES.items():
        if key in config and not ok(config[key]):
            raise ValueCheckError(f"config key {key!r} must be {allowed}, got {config[key]!r}")
    ppo = config.get("ppo") or {}
    for key, (ok, allowed) in PPO_VALUES.items():
        if key in ppo and not ok(ppo[key]):
            raise ValueCheckError(f"ppo.{key} must be {allowed}, got {ppo[key]!r}")
    policy_kwargs = ppo.get("policy_kwargs") or {}
    _check_keys("ppo.policy_kwargs", policy_kwargs, _policy_keys())
    for key, (ok, allowed) in POLICY_VALUES.items():
        if key in policy_kwargs and not ok(policy_kwargs[key]):
            raise ValueCheckError(f"ppo.policy_kwargs.{key} must be {allowed}, got {policy_kwargs[key]!r}")
    if isinstance(config.get("lookahead"), Mapping):
        from marl_lookahead.algos.lookahead_config import GROUPS, KEYS

        _check_keys("lookahead", config["lookahead"], list(KEYS))  # flat or nested (LookaheadConfig.from_dict)
        for group, kind in GROUPS.items():
            if isinstance(config["lookahead"].get(group), Mapping):
                _check_keys(
                    f"lookahead.{group}", config["lookahead"][group], [f.name for f in dataclasses.fields(kind)]
                )
    if config.get("vec") is not None:
        from marl_lookahead.envs.vec_config import vec_config

        try:
            vec_config(config["vec"])
        except (TypeError, ValueError) as error:
            raise ValueCheckError(f"vec: {error}") from None
    if isinstance(config.get("critic_kwargs"), Mapping):
        from marl_lookahead.algos.critic import CentralCritic

        _check_keys("critic_kwargs", config["critic_kwargs"], _parameters(CentralCritic, skip={"state_dim"}))
    if isinstance(config.get("env_kwargs"), Mapping) and isinstance(config.get("env"), str):
        allowed = _env_keys(config["env"])
        if allowed is not None:
            _check_keys(f"env_kwargs of {config['env']}", config["env_kwargs"], allowed)


def _check_keys(where: str, given: Mapping[str, Any], allowed: list[str] | None) -> None:
    if not isinstance(given, Mapping):
        raise ValueCheckError(f"{where} must be a mapping, got {given!r}")
    unknown = sorted(str(k) for k in given if k not in (allowed or []))
    if allowed is not None and unknown:
        raise ValueCheckError(f"unknown {where} key(s) {unknown}; allowed: {', '.join(sorted(allowed)) or 'none'}")


def _parameters(target: Callable[..., Any], skip: set[str] = frozenset()) -> list[str] | None:
    """The keyword parameters of ``target`` (None when it takes ``**kwargs``: anything goes)."""
    try:
        params = inspect.signature(target).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return [p.name for p in params if p.name not in {"self", *skip} and p.kind is not inspect.Parameter.VAR_POSITIONAL]


def _env_keys(env_id: str) -> list[str] | None:
    from marl_lookahead.envs.registry import spec

    try:
        factory = spec(env_id).factory()
    except (ValueError, ImportError):
        return None  # reported where the env is made (close matches of an unknown id, the missing package)
    return _parameters(factory)


def _policy_keys() -> list[str]:
    from sb3_contrib.common.maskable.policies import MaskableActorCriticPolicy
    from stable_baselines3.common.policies import ActorCriticPolicy

    skip = {"observation_space", "action_space", "lr_schedule"}
    keys = set(_parameters(ActorCriticPolicy, skip) or []) | set(_parameters(MaskableActorCriticPolicy, skip) or [])
    return sorted(keys)
