"""The env registry: ``make("mamujoco/HalfCheetah-2x3-v0")`` and friends.

Ids look like ``namespace/Name-vN``. Built-in ids are registered lazily on first use (so importing
``marl_lookahead`` stays cheap); third-party packages add theirs through the entry-point group
``marl_lookahead.envs``, whose entries point at a function that calls :func:`register`.
"""

from __future__ import annotations

import difflib
import importlib
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Callable

from pettingzoo import ParallelEnv

ENTRY_POINT_GROUP = "marl_lookahead.envs"

EntryPoint = Callable[..., ParallelEnv] | str


@dataclass(frozen=True)
class EnvSpec:
    """How to build one registered env: ``entry_point(**{**kwargs, **user_kwargs})``."""

    env_id: str
    entry_point: EntryPoint
    kwargs: dict[str, Any] = field(default_factory=dict)

    def make(self, **kwargs: Any) -> ParallelEnv:
        factory = _resolve(self.entry_point)
        return factory(**{**self.kwargs, **kwargs})


_REGISTRY: dict[str, EnvSpec] = {}
_loaded = False


def register(env_id: str, entry_point: EntryPoint, *, override: bool = False, **kwargs: Any) -> None:
    """Register ``env_id`` so that ``make(env_id)`` calls ``entry_point(**kwargs)``.

    ``entry_point`` is a callable returning a PettingZoo ``ParallelEnv`` or a ``"module:attr"`` string.
    Registering an id twice raises unless ``override=True``.
    """
    if not isinstance(env_id, str) or "/" not in env_id or any(c.isspace() for c in env_id):
        raise ValueError(
            f"env_id must be a string like 'namespace/Name-v0' without spaces, got {env_id!r}"
        )
    if not (callable(entry_point) or (isinstance(entry_point, str) and ":" in entry_point)):
        raise ValueError(
            f"entry_point for {env_id!r} must be a callable or a 'module:attr' string, got {entry_point!r}"
        )
    if env_id in _REGISTRY and not override:
        raise ValueError(f"env id {env_id!r} is already registered; pass override=True to replace it")
    _REGISTRY[env_id] = EnvSpec(env_id, entry_point, dict(kwargs))


def spec(env_id: str) -> EnvSpec:
    """The :class:`EnvSpec` of a registered id; unknown ids raise with the closest matches."""
    _ensure_loaded()
    if env_id not in _REGISTRY:
        close = difflib.get_close_matches(str(env_id), list(_REGISTRY), n=5, cutoff=0.5)
        hint = f" Did you mean: {', '.join(close)}?" if close else ""
        raise ValueError(
            f"unknown env id {env_id!r}.{hint} Call marl_lookahead.list_envs() for all "
            f"{len(_REGISTRY)} registered ids."
        )
    return _REGISTRY[env_id]


def make(env_id: str, **kwargs: Any) -> ParallelEnv:
    """Build the registered env ``env_id``; ``kwargs`` override the registered defaults."""
    return spec(env_id).make(**kwargs)


def list_envs(namespace: str | None = None) -> list[str]:
    """All registered ids, sorted; only those under ``namespace/`` when it is given."""
    _ensure_loaded()
    ids = sorted(_REGISTRY)
    if namespace is None:
        return ids
    return [env_id for env_id in ids if env_id.startswith(f"{namespace}/")]


def _resolve(entry_point: EntryPoint) -> Callable[..., ParallelEnv]:
    if callable(entry_point):
        return entry_point
    module_name, _, attr = entry_point.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def _ensure_loaded() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    _register_builtins()
    for plugin in entry_points(group=ENTRY_POINT_GROUP):
        hook = plugin.load()
        if callable(hook):
            hook()


def _register_builtins() -> None:
    from marl_lookahead.envs.mamujoco import REGISTERED_CONFS

    for scenario, agent_conf in REGISTERED_CONFS:
        register(
            f"mamujoco/{scenario}-{agent_conf}-v0",
            "marl_lookahead.envs.mamujoco:parallel_env",
            scenario=scenario,
            agent_conf=agent_conf,
        )
    register("toy/TwoVariable-v0", "marl_lookahead.envs.toy:TwoVariable")
    register("toy/CookPurchaser-v0", "marl_lookahead.envs.toy:CookPurchaser")
