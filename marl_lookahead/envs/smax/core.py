"""The jitted SMAX functions shared by the single env and the native vector env.

One :class:`SMAXCore` per (map, options) wraps jaxmarl's ``HeuristicEnemySMAX`` (the allies are the
learning agents, the enemy team plays jaxmarl's scripted heuristic) and compiles, once, a reset and a
step of ONE copy, plus their ``vmap`` over copies. Both env classes call these very functions, so a
vector copy and a single env given the same key and actions return the same numbers.

A copy is ``(key, state)``: a jax PRNG key (uint32 ``(2,)``) and jaxmarl's state pytree. Every call
splits the key the same way: ``reset`` uses ``key -> (key', reset key)``, ``step`` uses
``key -> (key', step key)``, so the random stream of an episode depends only on the seed.

Episode ends. jaxmarl only has ``dones["__all__"]`` = ``all allies dead | all enemies dead |
step >= max_steps``, and it tests the step counter before incrementing it, so its time limit fires
after ``max_steps + 1`` steps. Here: ``terminated`` = a team is wiped out (win, loss or draw; jaxmarl's
unit-alive test after the step); ``truncated`` = ``max_steps`` steps are done with both teams alive
(exactly ``max_steps``, one step before jaxmarl's flag); ``success`` = every enemy is dead and at least
one ally is alive (exactly when jaxmarl pays ``won_battle_bonus``).
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import sys
from typing import Any, NamedTuple

import numpy as np

from marl_lookahead import optional

MAPS = (
    "3m",
    "2s3z",
    "3s5z",
    "8m",
    "5m_vs_6m",
    "10m_vs_11m",
    "3s_vs_5z",
    "6h_vs_8z",
    "25m",
    "27m_vs_30m",
    "3s5z_vs_3s6z",
)
"""The jaxmarl SMAX maps registered as ``smax/<map>-v0`` (fixed unit types and start positions)."""

ENV_OPTIONS = ("max_steps", "enemy_shoots", "attack_mode", "see_enemy_actions", "walls_cause_death", "won_battle_bonus")
"""Keyword options passed on to jaxmarl's ``HeuristicEnemySMAX`` (defaults: jaxmarl's)."""

MAX_SEED = 2**32
"""Seeds must lie in ``[0, MAX_SEED)``: jax folds larger or negative ints onto the same keys."""

_built_in_pid: int | None = None  # the process that built (and so started jax for) the first core


@contextlib.contextmanager
def _quiet_stdout():
    """Swallow jaxmarl's import-time prints (it resets ``sys.stdout`` to ``sys.__stdout__`` midway,
    so both are swapped)."""
    saved = sys.stdout, sys.__stdout__
    sys.stdout = sys.__stdout__ = io.StringIO()
    try:
        yield
    finally:
        sys.stdout, sys.__stdout__ = saved


def import_jax():
    """``(jax, jnp, HeuristicEnemySMAX, map_name_to_scenario)``.

    :raises optional.MissingPackageError: jaxmarl or jax is not installed (says how to install them).
    :raises optional.IncompatiblePackageError: one is installed in an unsupported version or fails to import.
    """
    install = "`pip install 'marl-lookahead[smax]'` (or `make smax`)"
    versions = {package: optional.check(package, "SMAX envs", install) for package in ("jaxmarl", "jax")}
    try:
        with _quiet_stdout():
            import jax
            import jax.numpy as jnp
            from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario
    except ImportError as error:
        raise optional.IncompatiblePackageError(
            "jaxmarl",
            "SMAX envs",
            versions["jaxmarl"],
            optional.supported("jaxmarl"),
            f"{type(error).__name__}: {error}",
        ) from error
    return jax, jnp, HeuristicEnemySMAX, map_name_to_scenario


class View(NamedTuple):
    """What the agents see of one copy: ``obs`` (n_allies, O) float32, ``world_state`` (S,) float32,
    ``masks`` (n_allies, A) bool (jaxmarl's ``get_avail_actions``). Batched copies add a leading axis."""

    obs: Any
    world_state: Any
    masks: Any


class Transition(NamedTuple):
    """One step of one copy, on the device (inside the jitted functions)."""

    key: Any
    state: Any
    view: View
    reward: Any
    terminated: Any
    truncated: Any
    success: Any


class HostStep(NamedTuple):
    """A step's numbers on the host (numpy; copies, if any, on the leading axis), see
    :meth:`SMAXCore.unpack`. ``final_obs`` / ``final_world_state``: the ended episode's last ones
    (vector steps only, else None)."""

    view: View
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray
    final_obs: np.ndarray | None
    final_world_state: np.ndarray | None


class SMAXCore:
    """Compiled reset/step of one SMAX map (see the module docstring); get one with :func:`smax_core`.

    :ivar env: the jaxmarl ``HeuristicEnemySMAX``.
    :ivar reset: ``key (2,) -> (key, state, View)``, jitted.
    :ivar step: ``(key, state, actions (n_allies,) int32) -> (key, state, buffer (K,) float32)``,
        jitted, no auto-reset; the buffer packs the view, reward, terminated, truncated and success
        (one device-to-host copy per step; read it with :meth:`unpack`).
    :ivar vreset: ``reset`` over keys ``(n, 2)``.
    :ivar vstep: ``(keys, states, actions (n, n_allies)) -> (keys, states, buffer (n, K'))``: every
        copy steps and the copies whose episode ended reset in the same call; each buffer row packs
        the new episode's view, the ended episode's last obs and world state, then the step's numbers.
    :ivar vreset_where: ``(keys, states, mask (n,)) -> (keys, states, View)``: reset the copies in
        ``mask`` and keep the others' key and state; the View is the reset one (use it where ``mask``).
    """

    def __init__(self, map_name: str, options: dict[str, Any]) -> None:
        jax, jnp, HeuristicEnemySMAX, map_name_to_scenario = import_jax()
        self._jax, self._jnp = jax, jnp
        self.env = HeuristicEnemySMAX(scenario=map_name_to_scenario(map_name), **options)
        self.allies = list(self.env.agents)
        self.n_allies = len(self.allies)
        self.n_actions = int(self.env.action_spaces[self.allies[0]].n)
        self.obs_size = int(self.env.observation_spaces[self.allies[0]].shape[0])
        self.reset = jax.jit(self._reset)
        self.step = jax.jit(self._step_packed)
        self.vreset = jax.jit(jax.vmap(self._reset))
        self.vstep = jax.jit(jax.vmap(self._step_autoreset))
        self.vreset_where = jax.jit(jax.vmap(self._reset_where))

    def _view(self, obs: dict, state: Any) -> View:
        return View(
            obs=self._jnp.stack([obs[agent] for agent in self.allies]),
            world_state=obs["world_state"],
            masks=self._masks(state),
        )

    def _masks(self, state: Any):
        masks = self.env.get_avail_actions(state)
        return self._jnp.stack([masks[agent] for agent in self.allies]).astype(bool)

    def _strong(self, state):
        """``state`` without weakly typed leaves, so that states from reset, step and numpy snapshots
        share one jit signature (a weak leaf would make every such switch compile again)."""
        return self._jax.tree.map(lambda leaf: self._jax.lax.convert_element_type(leaf, leaf.dtype), state)

    def _reset(self, key):
        key, reset_key = self._jax.random.split(key)
        obs, state = self.env.reset(reset_key)
        return key, self._strong(state), self._view(obs, state)

    def _step(self, key, state, actions) -> Transition:
        jnp = self._jnp
        key, step_key = self._jax.random.split(key)
        joint = {agent: actions[i] for i, agent in enumerate(self.allies)}
        obs, state, rewards, _, _ = self.env.step_env(step_key, state, joint)
        alive = state.state.unit_alive
        allies_dead = ~jnp.any(alive[: self.n_allies])
        enemies_dead = ~jnp.any(alive[self.n_allies :])
        terminated = allies_dead | enemies_dead
        return Transition(
            key=key,
            state=self._strong(state),
            view=self._view(obs, state),
            reward=rewards[self.allies[0]],  # the team reward: every ally gets the same
            terminated=terminated,
            truncated=(state.state.step >= self.env.max_steps) & ~terminated,
            success=enemies_dead & ~allies_dead,
        )

    def _reset_where(self, key, state, reset):
        new_key, new_state, new_view = self._reset(key)
        keep = functools.partial(self._jax.tree.map, lambda new, old: self._jnp.where(reset, new, old))
        return keep(new_key, key), keep(new_state, state), new_view

    def _step_packed(self, key, state, actions):
        stepped = self._step(key, state, actions)
        return stepped.key, stepped.state, self._pack(stepped)

    def _step_autoreset(self, key, state, actions):
        """One step, then a reset where the episode ended; ``(key, state, buffer)``. The masks are
        computed once, for the returned state (XLA drops the unused ones)."""
        stepped = self._step(key, state, actions)
        done = stepped.terminated | stepped.truncated
        new_key, new_state, new_view = self._reset(stepped.key)
        keep = functools.partial(self._jax.tree.map, lambda new, old: self._jnp.where(done, new, old))
        state = keep(new_state, stepped.state)
        old = stepped.view
        obs, world_state = keep(new_view.obs, old.obs), keep(new_view.world_state, old.world_state)
        view = View(obs, world_state, self._masks(state))
        after = stepped._replace(key=keep(new_key, stepped.key), state=state, view=view)
        return after.key, after.state, self._pack(after, old.obs, old.world_state)

    def _pack(self, stepped: Transition, *final: Any):
        """One float32 vector: the view, the ``final`` arrays, then reward, terminated, truncated and
        success (all exact in float32)."""
        jnp = self._jnp
        flags = jnp.stack([stepped.reward, stepped.terminated, stepped.truncated, stepped.success])
        parts = (*stepped.view, *final, flags)
        return jnp.concatenate([part.reshape(-1).astype(jnp.float32) for part in parts])

    def unpack(self, buffer: np.ndarray, final: bool) -> HostStep:
        """The :class:`HostStep` of a :attr:`step` (``final=False``) or :attr:`vstep` (``final=True``)
        buffer in numpy (``(K,)`` or ``(n, K')``)."""
        lead, obs, state = buffer.shape[:-1], (self.n_allies, self.obs_size), (self.env.state_size,)
        shapes = [obs, state, (self.n_allies, self.n_actions), *([obs, state] if final else []), (4,)]
        parts, start = [], 0
        for shape in shapes:
            width = int(np.prod(shape))
            parts.append(buffer[..., start : start + width].reshape(*lead, *shape))
            start += width
        flags = parts[-1]
        return HostStep(
            view=View(parts[0], parts[1], parts[2].astype(bool)),
            reward=flags[..., 0].copy(),
            terminated=flags[..., 1] > 0.5,
            truncated=flags[..., 2] > 0.5,
            success=flags[..., 3] > 0.5,
            final_obs=parts[3] if final else None,
            final_world_state=parts[4] if final else None,
        )

    # ------------------------------------------------------------------ host-side helpers
    def key(self, seed: int):
        """The jax PRNG key of ``seed`` (uint32 ``(2,)``)."""
        return self._jax.random.PRNGKey(seed)

    def to_numpy(self, tree: Any) -> Any:
        """The pytree with every leaf as a writable numpy array (copied from the device)."""
        return self._jax.tree.map(np.array, self._jax.device_get(tree))

    def to_jax(self, tree: Any) -> Any:
        """The pytree with every leaf as a jax array."""
        return self._jax.tree.map(self._jnp.asarray, tree)

    def stack(self, trees: list) -> Any:
        """Stack per-copy pytrees into one batched pytree (leading axis = copy)."""
        return self._jax.tree.map(lambda *leaves: self._jnp.stack(leaves), *trees)

    def unstack(self, tree: Any, n: int) -> list:
        """Split a batched pytree (numpy leaves) into ``n`` per-copy pytrees."""
        return [self._jax.tree.map(lambda leaf: leaf[i], tree) for i in range(n)]  # noqa: B023 (called at once)


@functools.cache
def _cached_core(map_name: str, options: tuple[tuple[str, Any], ...]) -> SMAXCore:
    return SMAXCore(map_name, dict(options))


def smax_core(map_name: str, **options: Any) -> SMAXCore:
    """The (cached, so compiled once per process) :class:`SMAXCore` of ``map_name`` with ``options``.

    Raises ``RuntimeError`` in a process forked from one that had built a core: jax is multithreaded
    and deadlocks after ``fork`` (``make_vec(..., backend="async")`` therefore starts its workers with
    ``"forkserver"`` once jax is loaded; ``start_method="fork"`` would hit this).
    """
    global _built_in_pid
    if _built_in_pid is not None and _built_in_pid != os.getpid():
        raise RuntimeError(
            "an SMAX env cannot be built in a process forked after jax started (jax deadlocks after "
            "fork), e.g. by make_vec(..., backend='async', start_method='fork'); use backend='native' "
            "(the default), 'sync', or 'async' with start_method='forkserver' or 'spawn'"
        )
    if map_name not in MAPS:
        raise ValueError(f"map_name must be one of {MAPS}, got {map_name!r}")
    unknown = sorted(set(options) - set(ENV_OPTIONS))
    if unknown:
        raise ValueError(f"unknown SMAX option(s) {unknown}; allowed: {ENV_OPTIONS}")
    try:
        core = _cached_core(map_name, tuple(sorted(options.items())))
    except TypeError as error:  # an unhashable option value
        raise ValueError(f"SMAX options must be hashable scalars, got {options!r} ({error})") from None
    _built_in_pid = os.getpid()
    return core


def check_seed(seed: Any) -> int:
    """``seed`` as an int in ``[0, MAX_SEED)``; ``ValueError`` naming it otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < MAX_SEED:
        raise ValueError(f"seed must be an integer in [0, 2**32) or None, got {seed!r}")
    return int(seed)
