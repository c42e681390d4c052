"""Small one-step cooperative games that show "teammate delay".

Both games give every agent the same constant observation ``[1.0]``, last one step (the episode
terminates after the first joint action) and pay every agent the same reward.
"""

from __future__ import annotations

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
