"""MPE ``simple_spread`` (through ``mpe2``) as a cooperative ``ParallelEnv`` with one team reward.

Two task versions, named after the mpe2 task they wrap:

- ``mpe/simple_spread-v3`` and ``mpe/simple_spread-continuous-v3``: mpe2's ``simple_spread_v3`` task.
  mpe2 1.0 and 1.1 ship it as ``mpe2.simple_spread_v3``; mpe2 1.2 renamed the module to
  ``simple_spread_v4``, whose defaults give the same task (the same observations, rewards and 25-step
  episodes, pinned against numbers recorded from mpe2 1.1.1 in ``tests/test_mpe.py``), so on mpe2 1.2 the
  v3 ids are built from it. The one v3 rule that v4 changed is kept: with ``terminate_on_success=True``,
  success on the last allowed cycle is a truncation (the time limit wins).
- ``mpe/simple_spread-v4`` and ``mpe/simple_spread-continuous-v4``: mpe2's ``simple_spread_v4``
  (mpe2 >= 1.2) as it is: success on the last cycle is a termination.

``Discrete(5)`` actions (no-op, left, right, down, up), or ``Box(0, 1, (5,))`` with
``continuous_actions=True`` (out-of-range values are clipped to the box, as mpe2 itself does). N agents
``agent_0 .. agent_{N-1}`` must cover N landmarks without colliding.

Reward: mpe2 pays agent ``i`` the mix ``(1 - local_ratio) * global + local_ratio * local_i`` (global: minus
the sum over landmarks of the closest agent's distance; local_i: minus one per collision of agent i).
Every agent here gets the **sum of those N rewards** (the shared-reward convention of MAPPO's and
EPyMARL's MPE tasks); mpe2's per-agent rewards are in ``infos[agent]["agent_rewards"]`` (one dict
``{agent: float}`` shared by all agents). Episodes end for all agents together: truncated after
``max_cycles`` steps, or terminated once every landmark is covered when ``terminate_on_success=True``.
The wrapper steps mpe2's AEC env directly (one ``step`` per agent, the world moves after the last one),
which gives the same numbers as mpe2's ``parallel_env`` at less cost.

``state()`` is mpe2's global state: the N agents' observations concatenated, shape ``(N * obs_dim,)``
(``obs_dim = 6 N``), so ``obs == state()[obs_indices(agent)]`` exactly.
"""

from __future__ import annotations

import numbers
from types import ModuleType
from typing import Any

import numpy as np
from gymnasium import spaces
from packaging.specifiers import SpecifierSet
from packaging.version import Version
from pettingzoo import ParallelEnv

from marl_lookahead import optional
from marl_lookahead.envs.validation import check_actions
from marl_lookahead.validation import check_positive

TASK_VERSIONS = (3, 4)
V4_SINCE = "1.2"  # the first mpe2 release with simple_spread_v4 (and without simple_spread_v3)
INSTALL = "`pip install 'marl-lookahead[mpe]'`"


def mpe2_module(task_version: int) -> ModuleType:
    """mpe2's module for the ``simple_spread`` task ``task_version`` (3 or 4) in the installed mpe2.

    :raises optional.MissingPackageError: mpe2 is not installed.
    :raises optional.IncompatiblePackageError: mpe2 is installed but outside the supported range, has no
        such task (v4 on mpe2 < 1.2) or fails to import.
    """
    if task_version not in TASK_VERSIONS:
        raise ValueError(f"task_version must be one of {TASK_VERSIONS}, got {task_version!r}")
    feature = f"mpe/simple_spread-v{task_version}"
    version = optional.check("mpe2", feature, INSTALL)
    if task_version == 4 and Version(version) < Version(V4_SINCE):
        upper = [str(s) for s in SpecifierSet(optional.supported("mpe2")) if s.operator in ("<", "<=")]
        v4_range = ",".join([f">={V4_SINCE}", *upper])
        raise optional.IncompatiblePackageError(
            "mpe2",
            feature,
            version,
            v4_range,
            f"simple_spread_v4 came with mpe2 {V4_SINCE} (with this mpe2, use mpe/simple_spread-v3)",
        )
    # mpe2 >= 1.2 builds the v3 task from simple_spread_v4 (its defaults are the v3 task)
    name = "simple_spread_v4" if Version(version) >= Version(V4_SINCE) else "simple_spread_v3"
    return optional.import_module(f"mpe2.{name}", "mpe2", feature, INSTALL)


class SimpleSpread(ParallelEnv):
    """mpe2's ``simple_spread`` task with the summed team reward (see the module docstring).

    :param N: number of agents and of landmarks (>= 1).
    :param local_ratio: weight in [0, 1] of each agent's collision penalty in mpe2's per-agent reward.
    :param max_cycles: steps per episode (>= 1); the episode is truncated after them.
    :param continuous_actions: ``Box(0, 1, (5,))`` actions instead of ``Discrete(5)``.
    :param terminate_on_success: end the episode (terminated) once every landmark is covered.
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"`` (passed to mpe2).
    :param task_version: 3 (mpe2's ``simple_spread_v3`` task) or 4 (``simple_spread_v4``, mpe2 >= 1.2).
    """

    metadata = {
        "render_modes": ["human", "rgb_array"],
        "name": "simple_spread_v4",
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(
        self,
        N: int = 3,
        local_ratio: float = 0.5,
        max_cycles: int = 25,
        continuous_actions: bool = False,
        terminate_on_success: bool = False,
        render_mode: str | None = None,
        task_version: int = 4,
    ) -> None:
        _check_kwargs(N, local_ratio, max_cycles, continuous_actions, terminate_on_success, render_mode)
        module = mpe2_module(task_version)
        self.task_version = task_version
        self.metadata = {**self.metadata, "name": f"simple_spread_v{task_version}"}
        # mpe2's AEC env itself, stepped agent by agent: its parallel_env wrapper adds per-agent
        # wrappers and computes (then drops) one observation per agent per sub-step.
        self._env = module.raw_env(
            N=int(N),
            local_ratio=float(local_ratio),
            max_cycles=int(max_cycles),
            continuous_actions=bool(continuous_actions),
            terminate_on_success=bool(terminate_on_success),
            render_mode=render_mode,
        )
        self.max_cycles = int(max_cycles)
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
            raise ValueError("SimpleSpread.step called before reset() or after the episode ended; call reset()")
        joint = check_actions(actions, self.possible_agents, self._action_spaces)
        if self.continuous_actions:
            inner = {agent: np.clip(action, 0.0, 1.0) for agent, action in joint.items()}
        else:
            inner = {agent: int(action) for agent, action in joint.items()}
        for agent in self.possible_agents:  # the AEC cycle: the world steps after the last agent
            self._env.step(inner[agent])
        terminated = any(self._env.terminations.values())
        truncated = any(self._env.truncations.values())
        if self.task_version == 3 and terminated and self._env.steps >= self.max_cycles:
            terminated, truncated = False, True  # v3: the time limit wins over success on the last cycle
        obs = {agent: self._env.observe(agent) for agent in self.possible_agents}
        agent_rewards = {agent: float(self._env.rewards[agent]) for agent in self.possible_agents}
        team = float(sum(agent_rewards.values()))
        info = {"agent_rewards": agent_rewards}
        agents = self.agents
        if terminated or truncated:
            self.agents = []
        return (
            obs,
            {agent: team for agent in agents},
            {agent: terminated for agent in agents},
            {agent: truncated for agent in agents},
            {agent: info for agent in agents},
        )

    def render(self):
        return self._env.render()

    def close(self) -> None:
        self._env.close()


def _check_kwargs(
    N: Any, local_ratio: Any, max_cycles: Any, continuous_actions: Any, terminate_on_success: Any, render_mode: Any
) -> None:
    """``ValueError`` naming the bad constructor argument, its value and what is allowed."""
    check_positive("N", N, integer=True)
    check_positive("max_cycles", max_cycles, integer=True)
    real = isinstance(local_ratio, numbers.Real) and not isinstance(local_ratio, bool)
    if not real or not 0.0 <= local_ratio <= 1.0:
        raise ValueError(f"local_ratio must be a number in [0, 1], got {local_ratio!r}")
    for name, value in (("continuous_actions", continuous_actions), ("terminate_on_success", terminate_on_success)):
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{name} must be True or False, got {value!r}")
    if render_mode not in (None, *SimpleSpread.metadata["render_modes"]):
        raise ValueError(
            f"render_mode must be None or one of {SimpleSpread.metadata['render_modes']}, got {render_mode!r}"
        )
