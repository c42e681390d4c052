"""Reference hyperparameters per task, kept as YAML under ``marl_lookahead/configs/``."""

from __future__ import annotations

import copy
from functools import cache
from importlib import resources
from typing import Any

import yaml

from marl_lookahead.algos.critic import ACTIVATIONS
from marl_lookahead.algos.update import ALGOS

CONFIG_FILES = ("mamujoco.yaml", "toy.yaml", "discrete.yaml")


def presets(env_id: str, algo: str = "happo", regime: str | None = None) -> dict[str, dict[str, Any]]:
    """The preset for ``env_id``: ``{"ppo": agent_models kwargs, "trainer": Trainer kwargs,
    "lookahead": LookaheadConfig kwargs}``.

    :param regime: a named set of overrides from the preset file's ``regimes`` (e.g. ``"grl2"``, the
        authors' MA-MuJoCo settings, for plain and lookahead runs alike); None: the task's own preset.

    >>> cfg = presets("mamujoco/HalfCheetah-2x3-v0", algo="happo")
    >>> models = agent_models("mamujoco/HalfCheetah-2x3-v0", **cfg["ppo"])
    >>> trainer = Trainer("mamujoco/HalfCheetah-2x3-v0", models, **cfg["trainer"])
    >>> lookahead = LookaheadConfig(**cfg["lookahead"])  # Trainer(..., lookahead=lookahead)
    """
    if algo not in ALGOS:
        raise ValueError(f"algo={algo!r} is not allowed; use one of {ALGOS}")
    tables = _tables()
    if env_id not in tables:
        raise ValueError(f"no preset for env {env_id!r}; presets exist for {sorted(tables)}")
    preset = copy.deepcopy(tables[env_id])
    if regime is not None:
        allowed = _regimes().get(env_id, {})
        if regime not in allowed:
            raise ValueError(f"regime={regime!r} is not allowed for {env_id!r}; use None or one of {sorted(allowed)}")
        preset = _merge(preset, allowed[regime])
    preset["trainer"]["algo"] = algo
    policy_kwargs = preset["ppo"].get("policy_kwargs", {})
    if "activation_fn" in policy_kwargs:
        policy_kwargs["activation_fn"] = ACTIVATIONS[policy_kwargs["activation_fn"]]
    return preset


def lookahead_preset(env_id: str) -> dict[str, Any]:
    """The ``lookahead`` part of ``env_id``'s preset (``{}`` for envs without a preset)."""
    return copy.deepcopy(_tables().get(env_id, {}).get("lookahead", {}))


def preset_envs() -> list[str]:
    """The env ids that have a preset."""
    return sorted(_tables())


@cache
def _tables() -> dict[str, dict[str, Any]]:
    tables = {}
    for name in CONFIG_FILES:
        data = yaml.safe_load((resources.files("marl_lookahead") / "configs" / name).read_text())
        for env_id, overrides in data["tasks"].items():
            tables[env_id] = _merge(data["defaults"], overrides or {})
    return tables


@cache
def _regimes() -> dict[str, dict[str, dict[str, Any]]]:
    """``{env_id: {regime: overrides}}``: each file's ``regimes`` apply to every task of that file."""
    out = {}
    for name in CONFIG_FILES:
        data = yaml.safe_load((resources.files("marl_lookahead") / "configs" / name).read_text())
        for env_id in data["tasks"]:
            out[env_id] = data.get("regimes", {})
    return out


def _merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` applied recursively (neither is modified)."""
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out
