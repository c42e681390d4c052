"""MPE ``simple_spread`` (through ``mpe2``) as a cooperative ``ParallelEnv`` with one team reward.

Registered as ``mpe/simple_spread-v3`` (``Discrete(5)`` actions: no-op, left, right, down, up) and
``mpe/simple_spread-continuous-v3`` (the same env with ``continuous_actions=True``: ``Box(0, 1, (5,))``;
out-of-range values are clipped to the box, as mpe2 itself does). N agents ``agent_0 .. agent_{N-1}``
must cover N landmarks without colliding.

Reward: mpe2 pays agent ``i`` the mix ``(1 - local_ratio) * global + local_ratio * local_i`` (global: minus
the sum over landmarks of the closest agent's distance; local_i: minus one per collision of agent i).
Every agent here gets the **sum of those N rewards** (the shared-reward convention of MAPPO's and
EPyMARL's MPE tasks); mpe2's per-agent rewards are in ``infos[agent]["agent_rewards"]`` (one dict
``{agent: float}`` shared by all agents). Episodes end for all agents together, truncated after
``max_cycles`` steps (mpe2 has no terminal states for this task). The wrapper steps mpe2's AEC env
directly (one ``step`` per agent, the world moves after the last one), which gives the same numbers as
mpe2's ``parallel_env`` at less cost.

``state()`` is mpe2's global state: the N agents' observations concatenated, shape ``(N * obs_dim,)``
(``obs_dim = 6 N``), so ``obs == state()[obs_indices(agent)]`` exactly.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead.envs.validation import check_actions


class SimpleSpread(ParallelEnv):
    """mpe2's ``simple_spread_v3`` with the summed team reward (see the module docstring).

    :param N: number of agents and of landmarks (>= 1).
    :param local_ratio: weight in [0, 1] of each agent's collision penalty in mpe2's per-agent reward.
    :param max_cycles: steps per episode (>= 1); the episode is truncated after them.
    :param continuous_actions: ``Box(0, 1, (5,))`` actions instead of ``Discrete(5)``.
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"`` (passed to mpe2).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "name": "simple_spread_v3",
                "is_parallelizable": True, "render_fps": 10}

    def __init__(self, N: int = 3, local_ratio: float = 0.5, max_cycles: int = 25,
                 continuous_actions: bool = False, render_mode: str | None = None) -> None:
        _check_kwargs(N, local_ratio, max_cycles, continuous_actions, render_mode)
        try:
            from mpe2 import simple_spread_v3
        except ImportError as error:
            raise ImportError(
                f"mpe/simple_spread needs mpe2 ({error}); install it with `pip install marl-lookahead[mpe]`"
            ) from error
        # mpe2's AEC env itself, stepped agent by agent: its parallel_env wrapper adds per-agent
        # wrappers and computes (then drops) one observation per agent per sub-step.
        self._env = simple_spread_v3.raw_env(
            N=int(N), local_ratio=float(local_ratio), max_cycles=int(max_cycles),
            continuous_actions=bool(continuous_actions), render_mode=render_mode,
        )
        self.possible_agents = list(self._env.possible_agents)
        self.agents: list[str] = []
        self.render_mode = render_mode
        self.continuous_actions = bool(continuous_actions)
        self._action_spaces = {a: self._env.action_space(a) for a in self.possible_agents}
        self._obs_dim = self._env.observation_space(self.possible_agents[0]).shape[0]
        self.state_space = self._env.state_space

    def observation_space(self, agent: str) -> spaces.Box:
        return self._env.observation_space(agent)

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def state(self) -> np.ndarray:
        """All agents' observations concatenated, float32 ``(N * obs_dim,)``."""
        return self._env.state()

    def obs_indices(self, agent: str) -> np.ndarray:
        """Indices of ``agent``'s observation in :meth:`state` (its block of ``obs_dim`` entries)."""
        start = self.possible_agents.index(agent) * self._obs_dim
        return np.arange(start, start + self._obs_dim, dtype=np.int64)

    def reset(self, seed: int | None = None, options: dict | None = None):
        self._env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        obs = {agent: self._env.observe(agent) for agent in self.agents}
        info: dict[str, Any] = {}
        return obs, {agent: info for agent in self.agents}

    def step(self, actions: dict[str, Any]):
        """One joint step; every agent gets the sum of mpe2's per-agent rewards."""
        if not self.agents:
            raise ValueError("SimpleSpread.step called before reset() or after the episode ended; "
                             "call reset()")
        joint = check_actions(actions, self.possible_agents, self._action_spaces)
        if self.continuous_actions:
            inner = {agent: np.clip(action, 0.0, 1.0) for agent, action in joint.items()}
        else:
            inner = {agent: int(action) for agent, action in joint.items()}
        for agent in self.possible_agents:  # the AEC cycle: the world steps after the last agent
            self._env.step(inner[agent])
        terminations, truncations = self._env.terminations, self._env.truncations
        obs = {agent: self._env.observe(agent) for agent in self.possible_agents}
        agent_rewards = {agent: float(self._env.rewards[agent]) for agent in self.possible_agents}
        team = float(sum(agent_rewards.values()))
        info = {"agent_rewards": agent_rewards}
        agents = self.agents
        if any(terminations.values()) or any(truncations.values()):
            self.agents = []
        return (
            obs,
            {agent: team for agent in agents},
            {agent: bool(terminations[agent]) for agent in agents},
            {agent: bool(truncations[agent]) for agent in agents},
            {agent: info for agent in agents},
        )

    def render(self):
        return self._env.render()

    def close(self) -> None:
        self._env.close()


def _check_kwargs(N: Any, local_ratio: Any, max_cycles: Any, continuous_actions: Any,
                  render_mode: Any) -> None:
    """``ValueError`` naming the bad constructor argument, its value and what is allowed."""
    for name, value in (("N", N), ("max_cycles", max_cycles)):
        if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    real = isinstance(local_ratio, numbers.Real) and not isinstance(local_ratio, bool)
    if not real or not 0.0 <= local_ratio <= 1.0:
        raise ValueError(f"local_ratio must be a number in [0, 1], got {local_ratio!r}")
    if not isinstance(continuous_actions, (bool, np.bool_)):
        raise ValueError(f"continuous_actions must be True or False, got {continuous_actions!r}")
    if render_mode not in (None, *SimpleSpread.metadata["render_modes"]):
        raise ValueError(
            f"render_mode must be None or one of {SimpleSpread.metadata['render_modes']}, got {render_mode!r}"
        )
