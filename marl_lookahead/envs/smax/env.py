"""SMAX (jaxmarl's SMAC-like battles) as a PettingZoo ``ParallelEnv``; see :class:`SMAXEnv`."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead.envs.smax.core import SMAXCore, View, check_seed, smax_core
from marl_lookahead.envs.validation import check_actions

UNIT_FEATURES = 4  # per unit in the world state: health fraction, x, y, weapon cooldown; then type bits


class SMAXEnv(ParallelEnv):
    """One SMAX battle: the allies ``agent_0 .. agent_{n-1}`` against jaxmarl's scripted enemy.

    Spaces: per agent ``Discrete(5 + n_enemies)`` (0-3 move, 4 stop, ``5 + j`` attack enemy ``j``)
    and a ``Box(-1, 1, (O,))`` float32 observation (jaxmarl's "unit_list" features); ``state()`` is
    jaxmarl's world state ``(S,)`` float32 = per unit ``[health fraction, x, y, weapon cooldown,
    one-hot unit type]``, then every unit's team, then every unit's type id (zeros for dead units'
    features).

    Infos: ``infos[agent]["action_mask"]`` (bool ``(A,)``, 1 = allowed) from reset() and every step(),
    for the next action. It is never all-zero: stop is always allowed, and it is a dead ally's only
    action. Actions outside the mask raise ``ValueError``. On the step that ends the episode every
    agent's info has ``"success"`` (the allies won). Dead allies stay in ``agents`` (all-zero
    observation, stop only) until the episode ends for everybody.

    Episode end: ``terminated`` when a team is wiped out, ``truncated`` after ``max_steps`` steps
    (jaxmarl's default 100) with both teams alive; see :mod:`marl_lookahead.envs.smax.core` (jaxmarl's
    own done flag comes one step later). Reward: jaxmarl's
    shared team reward (enemy health removed as a fraction, plus ``won_battle_bonus`` on a win).

    Seeding: ``reset(seed)`` starts from the jax key ``PRNGKey(seed)``; later ``reset()`` calls go on
    with the env's own key, so a seed fixes every later episode too. The jitted functions are compiled
    once per map and options per process (shared by all instances).

    :param map_name: one of :data:`marl_lookahead.envs.smax.MAPS`.
    :param options: jaxmarl options (:data:`marl_lookahead.envs.smax.ENV_OPTIONS`), e.g. ``max_steps``.
    """

    metadata = {"render_modes": [], "name": "smax_v0", "is_parallelizable": True}

    def __init__(self, map_name: str = "3m", **options: Any) -> None:
        self._core = core = smax_core(map_name, **options)
        self.map_name, self.max_steps = map_name, int(core.env.max_steps)
        self.possible_agents = [f"agent_{i}" for i in range(core.n_allies)]
        self.agents: list[str] = []
        self._observation_space = spaces.Box(-1.0, 1.0, shape=(core.obs_size,), dtype=np.float32)
        self._action_spaces = {agent: spaces.Discrete(core.n_actions) for agent in self.possible_agents}
        self.state_space = world_state_space(core)
        self._attack_ranges = np.asarray(core.env.unit_type_attack_ranges, dtype=np.float32)
        self._key = self._state = self._view = None
        self._needs_reset = True

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            key = self._core.key(check_seed(seed))
            for i, agent in enumerate(self.possible_agents):
                self._action_spaces[agent].seed(seed + i)
        elif self._key is None:
            key = self._core.key(int(np.random.default_rng().integers(2**32)))
        else:
            key = self._key
        self._key, self._state, view = self._core.reset(key)
        self._view = View(*self._core.to_numpy(tuple(view)))
        self.agents, self._needs_reset = list(self.possible_agents), False
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]):
        if self._needs_reset:
            raise ValueError("SMAXEnv.step called before reset() or after the episode ended; call reset() first")
        joint = check_actions(actions, self.possible_agents, self._action_spaces)
        for i, agent in enumerate(self.possible_agents):
            if not self._view.masks[i, joint[agent]]:
                raise ValueError(
                    f"action {int(joint[agent])} of {agent!r} is not available now (masked out); "
                    f"allowed actions: {np.flatnonzero(self._view.masks[i]).tolist()}"
                )
        actions = np.array([joint[agent] for agent in self.possible_agents], dtype=np.int32)
        self._key, self._state, buffer = self._core.step(self._key, self._state, actions)
        step = self._core.unpack(np.array(buffer), final=False)
        self._view = step.view
        terminated, truncated, reward = bool(step.terminated), bool(step.truncated), float(step.reward)
        obs, infos = self._observations(), self._infos()
        if terminated or truncated:
            for info in infos.values():
                info["success"] = bool(step.success)
            self.agents, self._needs_reset = [], True
        agents = self.possible_agents
        return (
            obs,
            {a: reward for a in agents},
            {a: terminated for a in agents},
            {a: truncated for a in agents},
            infos,
        )

    def state(self) -> np.ndarray:
        """The world state ``(S,)`` float32 (see the class docstring)."""
        if self._view is None:
            raise ValueError("SMAXEnv.state() called before reset()")
        return self._view.world_state.copy()

    def action_mask_from_state(self, agent: str, states: np.ndarray) -> np.ndarray:
        """The action masks of ``agent`` computed from world states ``(B, S)`` -> bool ``(B, A)``.

        The same rule as jaxmarl's ``get_avail_actions``: stop always; moves when alive (health
        fraction > 0); attack enemy ``j`` when both are alive and closer than the agent's attack range
        (by its unit type, the type id at the end of the state, rounded and clipped to the known types).
        """
        if agent not in self._action_spaces:
            raise ValueError(f"agent must be one of {self.possible_agents}, got {agent!r}")
        states = np.asarray(states, dtype=np.float32)
        if states.ndim != 2 or states.shape[1] != self.state_space.shape[0]:
            raise ValueError(f"states must have shape (B, {self.state_space.shape[0]}), got {states.shape}")
        core, i = self._core, self.possible_agents.index(agent)
        n_units = core.n_allies + core.env.num_enemies
        units = states[:, : n_units * _unit_width(core)].reshape(len(states), n_units, _unit_width(core))
        alive = units[:, :, 0] > 0
        unit_type = np.clip(np.rint(states[:, -n_units + i]), 0, len(self._attack_ranges) - 1).astype(int)
        offset = units[:, core.n_allies :, 1:3] - units[:, i : i + 1, 1:3]
        distance = np.sqrt(offset[..., 0] * offset[..., 0] + offset[..., 1] * offset[..., 1])
        in_range = distance < self._attack_ranges[unit_type][:, None]
        mask = np.zeros((len(states), core.n_actions), dtype=bool)
        mask[:, :4] = alive[:, i : i + 1]
        mask[:, 4] = True
        mask[:, 5:] = alive[:, i : i + 1] & alive[:, core.n_allies :] & in_range
        return mask

    def get_env_state(self) -> dict[str, Any]:
        """A snapshot for exact resume: the jax key, jaxmarl's state and the current view (numpy)."""
        if self._key is None:
            return {"needs_reset": True}
        key, state = self._core.to_numpy((self._key, self._state))
        view = tuple(part.copy() for part in self._view)
        return {"key": key, "state": state, "view": view, "needs_reset": self._needs_reset}

    def set_env_state(self, snapshot: dict[str, Any]) -> None:
        """Continue from :meth:`get_env_state` (of this env or of a native vector env copy)."""
        self._needs_reset = bool(snapshot["needs_reset"])
        if "key" in snapshot:
            self._key, self._state = self._core.to_jax((snapshot["key"], snapshot["state"]))
            self._view = View(*(np.array(part) for part in snapshot["view"]))
        self.agents = [] if self._needs_reset else list(self.possible_agents)

    def _observations(self) -> dict[str, np.ndarray]:
        return {agent: self._view.obs[i] for i, agent in enumerate(self.possible_agents)}

    def _infos(self) -> dict[str, dict[str, Any]]:
        return {agent: {"action_mask": self._view.masks[i]} for i, agent in enumerate(self.possible_agents)}


def _unit_width(core: SMAXCore) -> int:
    return UNIT_FEATURES + int(core.env.unit_type_bits)


def world_state_space(core: SMAXCore) -> spaces.Box:
    """Bounds of the world state: health fraction [0, 1], position inside the map, weapon cooldown
    unbounded (it keeps counting down while a unit does not fire), unit-type bits and teams {0, 1},
    type ids ``[0, n_types - 1]``."""
    env = core.env
    n_units, width = core.n_allies + env.num_enemies, _unit_width(core)
    low, high = np.zeros((n_units, width), np.float32), np.ones((n_units, width), np.float32)
    high[:, 1], high[:, 2] = env.map_width, env.map_height
    low[:, 3], high[:, 3] = -np.inf, np.inf
    tail_high = np.concatenate([np.ones(n_units), np.full(n_units, env.unit_type_bits - 1)])
    low = np.concatenate([low.reshape(-1), np.zeros(2 * n_units, np.float32)])
    high = np.concatenate([high.reshape(-1), tail_high.astype(np.float32)])
    return spaces.Box(low, high, dtype=np.float32)
