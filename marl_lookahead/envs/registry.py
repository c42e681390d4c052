"""The env registry: ``make("mamujoco/HalfCheetah-2x3-v0")`` and friends.

Ids look like ``namespace/Name-vN``. Built-in ids are registered lazily on first use (so importing
``marl_lookahead`` stays cheap); third-party packages add theirs through the entry-point group
``marl_lookahead.envs``, whose entries point at a function that calls :func:`register`. An env may also
register a native vector env (``vector_entry_point``) that :func:`marl_lookahead.make_vec` uses by
default instead of stepping Python-level copies.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

from pettingzoo import ParallelEnv

ENTRY_POINT_GROUP = "marl_lookahead.envs"

EntryPoint = Callable[..., Any] | str


@dataclass(frozen=True)
class EnvSpec:
    """How to build one registered env: ``entry_point(**{**kwargs, **user_kwargs})``, and, when
    ``vector_entry_point`` is set, its native vector env:
    ``vector_entry_point(n_envs, seed=seed, on_non_finite=..., **{**kwargs, **user_kwargs})``, an object
    with the duck type of :class:`marl_lookahead.VecParallelEnv`."""

    env_id: str
    entry_point: EntryPoint
    kwargs: dict[str, Any] = field(default_factory=dict)
    vector_entry_point: EntryPoint | None = None

    def make(self, **kwargs: Any) -> ParallelEnv:
        return self.factory()(**{**self.kwargs, **kwargs})

    def factory(self) -> Callable[..., ParallelEnv]:
        """The entry point, imported (``"module:attr"`` strings resolved)."""
        return _resolve(self.entry_point)

    def make_vec(self, n_envs: int, **kwargs: Any) -> Any:
        """The native vector env (``ValueError`` when none is registered)."""
        if self.vector_entry_point is None:
            raise ValueError(f"env id {self.env_id!r} has no native vector env")
        factory = _resolve(self.vector_entry_point)
        return factory(n_envs, **{**self.kwargs, **kwargs})


_REGISTRY: dict[str, EnvSpec] = {}
_loaded = False


def register(
    env_id: str,
    entry_point: EntryPoint,
    *,
    vector_entry_point: EntryPoint | None = None,
    override: bool = False,
    **kwargs: Any,
) -> None:
    """Register ``env_id`` so that ``make(env_id)`` calls ``entry_point(**kwargs)``.

    ``entry_point`` is a callable returning a PettingZoo ``ParallelEnv`` or a ``"module:attr"`` string.
    ``vector_entry_point`` (same forms, optional) builds a native vector env (see :class:`EnvSpec`);
    ``make_vec(env_id, n)`` then uses it unless another backend is asked for. Registering an id twice
    raises unless ``override=True``.
    """
    if not isinstance(env_id, str) or "/" not in env_id or any(c.isspace() for c in env_id):
        raise ValueError(f"env_id must be a string like 'namespace/Name-v0' without spaces, got {env_id!r}")
    for name, point in (("entry_point", entry_point), ("vector_entry_point", vector_entry_point)):
        if name == "vector_entry_point" and point is None:
            continue
        if not (callable(point) or (isinstance(point, str) and ":" in point)):
            raise ValueError(f"{name} for {env_id!r} must be a callable or a 'module:attr' string, got {point!r}")
    if env_id in _REGISTRY and not override:
        raise ValueError(f"env id {env_id!r} is already registered; pass override=True to replace it")
    _REGISTRY[env_id] = EnvSpec(env_id, entry_point, dict(kwargs), vector_entry_point)


def spec(env_id: str) -> EnvSpec:
    """The :class:`EnvSpec` of a registered id; unknown ids raise with the closest matches."""
    _ensure_loaded()
    if env_id not in _REGISTRY:
        close = difflib.get_close_matches(str(env_id), list(_REGISTRY), n=5, cutoff=0.5)
        hint = f" Did you mean: {', '.join(close)}?" if close else ""
        raise ValueError(
            f"unknown env id {env_id!r}.{hint} Call marl_lookahead.list_envs() for all {len(_REGISTRY)} registered ids."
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


def _resolve(entry_point: EntryPoint) -> Callable[..., Any]:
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
            vector_entry_point="marl_lookahead.envs.mamujoco.vector:MaMuJoCoVecEnv",
            scenario=scenario,
            agent_conf=agent_conf,
        )
    register("toy/TwoVariable-v0", "marl_lookahead.envs.toy:TwoVariable")
    register("toy/CookPurchaser-v0", "marl_lookahead.envs.toy:CookPurchaser")
    from marl_lookahead.envs.smax import MAPS

    for map_name in MAPS:  # needs jaxmarl only when built (pip install 'marl-lookahead[smax]')
        register(
            f"smax/{map_name}-v0",
            "marl_lookahead.envs.smax:SMAXEnv",
            vector_entry_point="marl_lookahead.envs.smax:SMAXVecEnv",
            map_name=map_name,
        )
    register("toy/MaskedLanes-v0", "marl_lookahead.envs.toy:MaskedLanes")
    register("toy/SlowLanes-v0", "marl_lookahead.envs.toy:SlowLanes")  # 2.5 ms of CPU per step, like GRF
    for version in (3, 4):  # mpe2's simple_spread_v3 / simple_spread_v4 tasks (see envs/mpe.py)
        register(f"mpe/simple_spread-v{version}", "marl_lookahead.envs.mpe:SimpleSpread", task_version=version)
        register(
            f"mpe/simple_spread-continuous-v{version}",
            "marl_lookahead.envs.mpe:SimpleSpread",
            task_version=version,
            continuous_actions=True,
        )
    for scenario in ("academy_3_vs_1_with_keeper", "academy_counterattack_hard", "academy_corner"):
        register(f"grf/{scenario}-v0", "marl_lookahead.envs.grf:FootballEnv", scenario=scenario)
