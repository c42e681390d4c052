"""Small cooperative games: two one-step games that show "teammate delay" and a masked lane game.

The one-step games give every agent the same constant observation ``[1.0]``, last one step (the
episode terminates after the first joint action) and pay every agent the same reward.
:class:`MaskedLanes` is a two-step game with per-agent action masks in its infos.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead.envs.validation import check_actions


class OneStepGame(ParallelEnv):
    """Base class: a cooperative matrix/function game played once per episode.

    Subclasses implement :meth:`make_action_spaces` and :meth:`payoff` (on the validated joint action).
    """

    metadata = {"render_modes": [], "name": "one_step_game", "is_parallelizable": True}

    def __init__(self) -> None:
        self._action_spaces = self.make_action_spaces()
        self.possible_agents = list(self._action_spaces)
        self.agents: list[str] = []
        self._obs_space = spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self.state_space = spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self._needs_reset = True

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def state(self) -> np.ndarray:
        """The constant global state ``[1.0]``, shape (1,)."""
        return np.ones(1, dtype=np.float32)

    def obs_indices(self, agent: str) -> np.ndarray:
        """Every agent observes the whole (constant) state."""
        return np.zeros(1, dtype=np.int64)

    def get_env_state(self) -> dict[str, bool]:
        """A snapshot for exact resume: only whether the episode has ended."""
        return {"needs_reset": self._needs_reset}

    def set_env_state(self, snapshot: dict[str, bool]) -> None:
        self._needs_reset = bool(snapshot["needs_reset"])
        self.agents = [] if self._needs_reset else list(self.possible_agents)

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.agents = list(self.possible_agents)
        self._needs_reset = False
        obs = {agent: self.state() for agent in self.agents}
        return obs, {agent: {} for agent in self.agents}

    def step(self, actions: dict[str, Any]):
        if self._needs_reset:
            raise ValueError(f"{type(self).__name__}.step called after the episode ended; call reset() first")
        joint = check_actions(actions, self.possible_agents, self._action_spaces)
        reward = float(self.payoff(joint))
        self._needs_reset = True
        agents, self.agents = self.agents, []
        obs = {agent: self.state() for agent in agents}
        rewards = {agent: reward for agent in agents}
        terminations = {agent: True for agent in agents}
        truncations = {agent: False for agent in agents}
        return obs, rewards, terminations, truncations, {agent: {} for agent in agents}

    def make_action_spaces(self) -> dict[str, spaces.Space]:
        """Fresh ``{agent: action space}`` for this instance (spaces carry their own RNG)."""
        raise NotImplementedError

    def payoff(self, joint: dict[str, np.ndarray]) -> float:
        """The shared reward of one validated joint action ``{agent: np.ndarray}``."""
        raise NotImplementedError


class TwoVariable(OneStepGame):
    """The paper's two-variable function game (section 4.1).

    Two agents pick ``a0, a1`` in [0, 1] (Box of shape (1,); values outside are clipped) and both get
    ``R = a0**3 - 2 * (a0 - a1)**2 + 3 * a0``. The optimum is (1, 1) with R = 4. Agent 1's best
    response to any a0 is a1 = a0, so agent 1 always chases where agent 0 *was*: teammate delay.
    """

    metadata = {**OneStepGame.metadata, "name": "two_variable_v0"}
    optimum_reward = 4.0

    def make_action_spaces(self) -> dict[str, spaces.Space]:
        return {agent: spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32) for agent in ("agent_0", "agent_1")}

    def payoff(self, joint: dict[str, np.ndarray]) -> float:
        a0 = float(np.clip(joint["agent_0"][0], 0.0, 1.0))
        a1 = float(np.clip(joint["agent_1"][0], 0.0, 1.0))
        return reward_two_variable(a0, a1)


def reward_two_variable(a0: np.ndarray | float, a1: np.ndarray | float) -> np.ndarray | float:
    """``R(a0, a1) = a0^3 - 2 (a0 - a1)^2 + 3 a0``, elementwise (for landscapes and tests)."""
    return a0**3 - 2.0 * (a0 - a1) ** 2 + 3.0 * a0


class CookPurchaser(OneStepGame):
    """The paper's Figure 1 as a discrete two-agent coordination game.

    ``agent_0`` is the cook and picks a dish, ``agent_1`` is the purchaser and picks the ingredients
    (both ``Discrete(3)``). They are paid only when the ingredients match the dish:

    ==========  ============  ==========  =====
    cook \\ buy  beef & buns   vegetables  pasta
    ==========  ============  ==========  =====
    hamburger   0.6           0           0
    salad       0             1.0         0
    pasta       0             0           0.6
    ==========  ============  ==========  =====

    Every matching pair is an equilibrium; (salad, vegetables) is the better one with reward 1.
    """

    metadata = {**OneStepGame.metadata, "name": "cook_purchaser_v0"}
    DISHES = ("hamburger", "salad", "pasta")
    INGREDIENTS = ("beef & buns", "vegetables", "pasta")
    PAYOFF = np.array([[0.6, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.6]])
    optimum_reward = 1.0

    def make_action_spaces(self) -> dict[str, spaces.Space]:
        return {"agent_0": spaces.Discrete(3), "agent_1": spaces.Discrete(3)}

    def payoff(self, joint: dict[str, np.ndarray]) -> float:
        return float(self.PAYOFF[int(joint["agent_0"]), int(joint["agent_1"])])


class MaskedLanes(ParallelEnv):
    """A two-step cooperative lane game with per-agent action masks that change with the state.

    Two agents each pick one of three lanes (``Discrete(3)``) in each of the two steps of an episode.
    Before every step the env blocks one lane per agent at random (``blocked_0``, ``blocked_1``, uniform
    and independent): that agent may not pick it (``infos[agent]["action_mask"]``, int8, 1 = allowed).
    The shared reward of a step is the mean of the agents' lane payoffs, ``LANE_PAYOFF = (0.2, 0.6,
    1.0)``. The masked optimum is clear: every agent takes lane 2 unless it is blocked for it, else lane
    1; a step then pays 0.9 on average and an episode ``optimum_return = 1.8``. On the step that ends
    the episode ``infos[agent]["success"]`` says whether both agents took their best allowed lane in
    both steps.

    Masks matter: lane 2 pays most but is blocked for each agent in a third of the steps. With
    ``illegal_action="raise"`` (default) a blocked pick raises ``ValueError`` naming the agent, the
    action and the allowed ones, so a learner that ignores the masks fails at once; with ``"miss"`` a
    blocked pick pays 0 for that agent (and the episode is no success), so an unaware learner has to
    learn from reward alone to avoid lane 2 exactly when it is blocked, while a masked one never
    considers it.

    State (7,) float32: ``[one_hot(blocked_0), one_hot(blocked_1), t / 2]`` with ``t`` the steps taken;
    every agent observes the whole state. :meth:`action_mask_from_state` is the mask rule on states
    (the model twin uses it), :meth:`is_terminal` the termination rule.
    """

    metadata = {"render_modes": [], "name": "masked_lanes_v0", "is_parallelizable": True}
    LANE_PAYOFF = np.array([0.2, 0.6, 1.0])
    N_LANES, EPISODE_STEPS = 3, 2
    ILLEGAL_ACTIONS = ("raise", "miss")
    optimum_return = 1.8

    def __init__(self, illegal_action: str = "raise") -> None:
        if illegal_action not in self.ILLEGAL_ACTIONS:
            raise ValueError(f"illegal_action={illegal_action!r} is not allowed; use one of {self.ILLEGAL_ACTIONS}")
        self.illegal_action = illegal_action
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents: list[str] = []
        self._action_spaces = {agent: spaces.Discrete(self.N_LANES) for agent in self.possible_agents}
        self._obs_space = spaces.Box(0.0, 1.0, shape=(7,), dtype=np.float32)
        self.state_space = spaces.Box(0.0, 1.0, shape=(7,), dtype=np.float32)
        self._rng = np.random.default_rng()
        self._blocked = np.zeros(2, dtype=np.int64)
        self._t, self._all_optimal = 0, True

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    def state(self) -> np.ndarray:
        """``[one_hot(blocked_0), one_hot(blocked_1), t / 2]``, shape (7,)."""
        state = np.zeros(7, dtype=np.float32)
        state[self._blocked[0]] = 1.0
        state[self.N_LANES + self._blocked[1]] = 1.0
        state[6] = self._t / self.EPISODE_STEPS
        return state

    def obs_indices(self, agent: str) -> np.ndarray:
        """Every agent observes the whole state."""
        return np.arange(7)

    def action_mask_from_state(self, agent: str, states: np.ndarray) -> np.ndarray:
        """The mask rule on a batch of states ``(B, 7)``: ``(B, 3)`` bool, every lane but the agent's
        blocked one (the argmax of its one-hot part, so any real-valued state gives two allowed lanes)."""
        index = self.possible_agents.index(agent)
        part = np.asarray(states)[:, index * self.N_LANES : (index + 1) * self.N_LANES]
        return np.arange(self.N_LANES) != part.argmax(axis=1)[:, None]

    def is_terminal(self, states: np.ndarray) -> np.ndarray:
        """Termination rule on states ``(B, 7)``: both steps taken (``t / 2 > 0.75``), shape (B,)."""
        return np.asarray(states)[:, 6] > 0.75

    @staticmethod
    def best_lane(blocked: int) -> int:
        """An agent's best allowed lane when lane ``blocked`` is blocked for it."""
        return 1 if blocked == 2 else 2

    def get_env_state(self) -> dict[str, Any]:
        """A snapshot for exact resume: blocked lanes, clock, success so far, RNG and liveness."""
        return {
            "blocked": self._blocked.copy(),
            "t": self._t,
            "all_optimal": self._all_optimal,
            "running": bool(self.agents),
            "rng": self._rng.bit_generator.state,
        }

    def set_env_state(self, snapshot: dict[str, Any]) -> None:
        self._blocked, self._t = np.array(snapshot["blocked"], dtype=np.int64), int(snapshot["t"])
        self._all_optimal = bool(snapshot["all_optimal"])
        self.agents = list(self.possible_agents) if snapshot["running"] else []
        self._rng.bit_generator.state = snapshot["rng"]

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self._t, self._all_optimal = 0, True
        self._block_lanes()
        return self._observe(), self._infos()

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise ValueError("MaskedLanes.step called after the episode ended; call reset() first")
        joint = check_actions(actions, self.possible_agents, self._action_spaces)
        lanes = [int(joint[agent]) for agent in self.possible_agents]
        illegal = [(a, lane) for a, lane, b in zip(self.possible_agents, lanes, self._blocked) if lane == b]
        if illegal and self.illegal_action == "raise":
            agent, lane = illegal[0]
            allowed = np.flatnonzero(self._mask(self.possible_agents.index(agent))).tolist()
            raise ValueError(f"action {lane} of {agent!r} is masked out; allowed actions: {allowed}")
        paid = [0.0 if lane == b else float(self.LANE_PAYOFF[lane]) for lane, b in zip(lanes, self._blocked)]
        reward = float(np.mean(paid))
        self._all_optimal &= all(lane == self.best_lane(b) for lane, b in zip(lanes, self._blocked))
        self._t += 1
        self._block_lanes()
        done = self._t >= self.EPISODE_STEPS
        agents, obs, infos = self.agents, self._observe(), self._infos()
        if done:
            self.agents = []
            for agent in agents:
                infos[agent]["success"] = self._all_optimal
        return (
            obs,
            {agent: reward for agent in agents},
            {agent: done for agent in agents},
            {agent: False for agent in agents},
            infos,
        )

    def _block_lanes(self) -> None:
        self._blocked = self._rng.integers(0, self.N_LANES, size=2)

    def _mask(self, index: int) -> np.ndarray:
        mask = np.ones(self.N_LANES, dtype=np.int8)
        mask[self._blocked[index]] = 0
        return mask

    def _observe(self) -> dict[str, np.ndarray]:
        state = self.state()
        return {agent: state.copy() for agent in self.agents}

    def _infos(self) -> dict[str, dict[str, Any]]:
        return {agent: {"action_mask": self._mask(i)} for i, agent in enumerate(self.possible_agents)}


class SlowLanes(MaskedLanes):
    """:class:`MaskedLanes` with a fixed compute cost per step: ``step_cost`` seconds (default 2.5 ms,
    about one Google Research Football step) of busy CPU work, not sleep, before each step. A stand-in for
    slow envs when measuring vector-env backends (``benchmarks/scaling.py``)."""

    def __init__(self, step_cost: float = 0.0025, illegal_action: str = "raise") -> None:
        if isinstance(step_cost, bool) or not isinstance(step_cost, (int, float)) or not step_cost >= 0:
            raise ValueError(f"step_cost must be a number of seconds >= 0, got {step_cost!r}")
        super().__init__(illegal_action=illegal_action)
        self.step_cost = float(step_cost)

    def step(self, actions: dict[str, Any]):
        end = time.perf_counter() + self.step_cost
        while time.perf_counter() < end:
            pass
        return super().step(actions)
