"""Small stub ParallelEnvs for the model-twin tests (and a check that they are valid envs).

``LinearEnv``: 4-D linear dynamics, heterogeneous Box actions, local observations that are nonlinear
functions of the state (no ``obs_indices``) and a state-based termination rule it does not expose
(no ``is_terminal``). ``GatherEnv``: the same dynamics, with observations that are gathers of the
state (``obs_indices``) and an ``is_terminal``.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test

from marl_lookahead.model import DynamicsEnsemble, ReplayBuffer

A = np.array(
    [[0.95, 0.10, 0.0, 0.0], [-0.10, 0.95, 0.0, 0.0], [0.0, 0.0, 0.90, 0.20], [0.0, 0.0, -0.20, 0.90]]
)
B = np.array([[0.3, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.3], [0.1, 0.1, 0.1]])
LIMIT = 1.2  # |s[0]| beyond this terminates


class LinearEnv(ParallelEnv):
    metadata = {"name": "linear_stub", "render_modes": [], "is_parallelizable": True}

    def __init__(self, max_steps: int = 30) -> None:
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents: list[str] = []
        self.max_steps = max_steps
        self.state_space = spaces.Box(-np.inf, np.inf, (4,), np.float64)
        self._action_spaces = {
            "agent_0": spaces.Box(-1.0, 1.0, (2,), np.float32),
            "agent_1": spaces.Box(-1.0, 1.0, (1,), np.float32),
        }
        self._obs_spaces = {
            "agent_0": spaces.Box(-np.inf, np.inf, (2,), np.float64),
            "agent_1": spaces.Box(-np.inf, np.inf, (3,), np.float64),
        }
        self._rng = np.random.default_rng(0)
        self._s = np.zeros(4)
        self._t = 0

    def observation_space(self, agent):
        return self._obs_spaces[agent]

    def action_space(self, agent):
        return self._action_spaces[agent]

    def state(self) -> np.ndarray:
        return self._s.copy()

    def observe(self, agent: str) -> np.ndarray:
        s = self._s
        if agent == "agent_0":
            return np.array([np.tanh(2 * s[0]), s[1] * s[2]])
        return np.array([np.sin(s[2]), s[3] ** 2, s[0] - s[3]])

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._s = self._rng.uniform(-0.5, 0.5, 4)
        self._t = 0
        self.agents = list(self.possible_agents)
        return {a: self.observe(a) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        if not self.agents:
            raise ValueError("episode over; call reset()")
        a = np.concatenate([np.clip(actions["agent_0"], -1, 1), np.clip(actions["agent_1"], -1, 1)])
        self._s = A @ self._s + B @ a
        self._t += 1
        reward = float(1.0 - np.sum(self._s**2) - 0.1 * np.sum(a**2))
        terminated = bool(abs(self._s[0]) > LIMIT)
        truncated = not terminated and self._t >= self.max_steps
        agents = self.agents
        if terminated or truncated:
            self.agents = []
        return (
            {x: self.observe(x) for x in agents},
            {x: reward for x in agents},
            {x: terminated for x in agents},
            {x: truncated for x in agents},
            {x: {} for x in agents},
        )


class GatherEnv(LinearEnv):
    metadata = {**LinearEnv.metadata, "name": "gather_stub"}
    INDICES = {"agent_0": np.array([0, 1]), "agent_1": np.array([1, 2, 3])}

    def observe(self, agent):
        return self._s[self.INDICES[agent]]

    def obs_indices(self, agent):
        return self.INDICES[agent].copy()

    def is_terminal(self, states):
        return np.abs(np.asarray(states)[:, 0]) > LIMIT


@functools.lru_cache(maxsize=None)
def fitted(env_name: str, steps: int = 4000, members: int = 4, elites: int = 3, hidden: tuple = (64, 64)):
    """(env, buffer, dynamics) for a stub env, fitted on random transitions (cached across tests)."""
    torch.set_num_threads(1)
    env = {"linear": LinearEnv, "gather": GatherEnv}[env_name]()
    buffer = ReplayBuffer.for_env(env, capacity=10_000)
    buffer.collect(env, steps=steps, seed=0)
    dyn = DynamicsEnsemble.for_env(
        env, members=members, elites=elites, hidden=hidden, projection_hidden=(32,), seed=0
    )
    report = dyn.fit(buffer, max_epochs=150)
    return env, buffer, dyn, report


def test_stub_envs_are_valid_parallel_envs():
    for env in (LinearEnv(), GatherEnv()):
        parallel_api_test(env, num_cycles=50)
        obs, _ = env.reset(seed=1)
        assert obs["agent_0"].shape == (2,) and obs["agent_1"].shape == (3,)


def test_gather_env_obs_are_state_gathers():
    env = GatherEnv()
    env.reset(seed=2)
    env.step({"agent_0": np.ones(2, np.float32), "agent_1": -np.ones(1, np.float32)})
    for agent in env.possible_agents:
        np.testing.assert_array_equal(env.observe(agent), env.state()[env.obs_indices(agent)])
