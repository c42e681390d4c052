"""Shared test stubs: small ParallelEnvs, trainers built on them and state comparisons.

- ``Hetero`` (``test/Hetero-v0``): heterogeneous obs sizes and Box / Discrete actions, 5-step episodes;
  ``HeteroWithSnapshots`` (``test/HeteroSnapshots-v0``) adds ``get_env_state``/``set_env_state``.
- ``Chain`` (``test/Chain-v0``): Discrete(2) actions over 3-step episodes, snapshots (oracle, resume).
- ``LinearEnv`` / ``GatherEnv``: 4-D linear dynamics for the model-twin tests (nonlinear local
  observations vs state gathers with ``obs_indices`` and ``is_terminal``); :func:`fitted` caches a
  dynamics ensemble fitted on one of them.
- ``Spaces``: per-agent spaces without an env; :func:`assert_copy_matches`: one copy of a vector step
  against a hand-stepped env.
"""

from __future__ import annotations

import functools

import numpy as np
import torch as th
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models, presets
from marl_lookahead.envs import register
from marl_lookahead.model import DynamicsEnsemble, ReplayBuffer


class Spaces:
    """Per-agent spaces without an env."""

    def __init__(self, obs, act):
        self.possible_agents = list(obs)
        self._obs, self._act = obs, act

    def observation_space(self, agent):
        return self._obs[agent]

    def action_space(self, agent):
        return self._act[agent]


def assert_copy_matches(step, i, agents, reference):
    """Copy ``i`` of a vector env's ``step`` (obs, rewards, terminated, truncated, info) equals the
    hand-stepped single env's ``reference`` (obs, state, reward, terminated, truncated, final_obs,
    final_state)."""
    obs, rewards, terminated, truncated, info = step
    o, state, r, te, tr, final_obs, final_state = reference
    assert rewards[i] == r and terminated[i] == te and truncated[i] == tr
    np.testing.assert_array_equal(info["state"][i], state)
    np.testing.assert_array_equal(info["final_state"][i], final_state)
    for agent in agents:
        np.testing.assert_array_equal(obs[agent][i], o[agent])
        np.testing.assert_array_equal(info["final_obs"][agent][i], final_obs[agent])


class Hetero(ParallelEnv):
    """Two agents with different obs sizes and action types; 5-step episodes that may end early.

    Reward ``1[a1 == 2] - (a0[0] - 0.5)^2``; terminates when ``state[0] > 1.5``. With ``nan_after`` the
    reward becomes NaN after that many steps of this copy.
    """

    metadata = {"name": "hetero_v0"}

    def __init__(self, nan_after=None):
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents = []
        self.state_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self._obs = {
            "agent_0": spaces.Box(-np.inf, np.inf, (3,), np.float32),
            "agent_1": spaces.Box(-np.inf, np.inf, (2,), np.float32),
        }
        self._act = {"agent_0": spaces.Box(-1, 1, (2,), np.float32), "agent_1": spaces.Discrete(3)}
        self.nan_after, self.steps = nan_after, 0
        self.rng = np.random.default_rng()

    def observation_space(self, agent):
        return self._obs[agent]

    def action_space(self, agent):
        return self._act[agent]

    def state(self):
        return self.s.copy()

    def _observe(self):
        return {"agent_0": self.s[:3].copy(), "agent_1": self.s[2:].copy()}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.s, self.t, self.agents = (
            self.rng.normal(size=4).astype(np.float32),
            0,
            list(self.possible_agents),
        )
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions):
        a0, a1 = np.clip(actions["agent_0"], -1, 1), int(actions["agent_1"])
        assert self._act["agent_0"].contains(a0.astype(np.float32)) and 0 <= a1 < 3
        reward = float(a1 == 2) - float(a0[0] - 0.5) ** 2
        self.steps += 1
        if self.nan_after is not None and self.steps > self.nan_after:
            reward = float("nan")
        self.s = (0.9 * self.s + 0.3 * self.rng.normal(size=4)).astype(np.float32)
        self.t += 1
        terminated, truncated = bool(self.s[0] > 1.5), self.t >= 5
        agents = self.agents
        if terminated or truncated:
            self.agents = []
        return (
            self._observe(),
            {a: reward for a in agents},
            {a: terminated for a in agents},
            {a: truncated for a in agents},
            {a: {} for a in agents},
        )


class HeteroWithSnapshots(Hetero):
    """Hetero whose episodes can be saved and restored mid-way (state, clock, RNG)."""

    def get_env_state(self):
        return {
            "s": self.s.copy(),
            "t": self.t,
            "running": bool(self.agents),
            "rng": self.rng.bit_generator.state,
        }

    def set_env_state(self, snapshot):
        self.s, self.t = snapshot["s"].copy(), snapshot["t"]
        self.agents = list(self.possible_agents) if snapshot["running"] else []
        self.rng.bit_generator.state = snapshot["rng"]


register("test/Hetero-v0", Hetero, override=True)
register("test/HeteroSnapshots-v0", HeteroWithSnapshots, override=True)


def hetero_trainer(algo="mappo", env="test/Hetero-v0", **kwargs):
    models = agent_models(env, seed=0, n_steps=8, batch_size=16, n_epochs=2, policy_kwargs=dict(net_arch=[16]))
    return Trainer(
        env,
        models,
        algo,
        n_envs=2,
        seed=0,
        verbose=0,
        critic_kwargs=dict(net_arch=[16], batch_size=16, n_epochs=2),
        **kwargs,
    )


def toy_trainer(env, algo, **kwargs):
    cfg = presets(env, algo)
    return Trainer(env, agent_models(env, seed=0, **cfg["ppo"]), seed=0, verbose=0, **{**cfg["trainer"], **kwargs})


def state_of(trainer):
    """Every tensor and counter that defines where training is."""
    out = {"steps": trainer.num_timesteps, "iteration": trainer.iteration}
    for agent, model in trainer.models.items():
        out[agent] = {k: v.clone() for k, v in model.policy.state_dict().items()}
        out[agent + "/opt"] = repr(model.policy.optimizer.state_dict())
    if trainer.critic is not None:
        out["critic"] = {k: v.clone() for k, v in trainer.critic.state_dict().items()}
        out["critic/opt"] = repr(trainer.critic.optimizer.state_dict())
    return out


def assert_same_state(a, b):
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], dict):
            for name in a[key]:
                assert th.equal(a[key][name], b[key][name]), f"{key}.{name}"
        else:
            assert a[key] == b[key], key


def resume_state(trainer):
    """state_of plus where the episodes in progress are."""
    out = state_of(trainer)
    out["episodes"] = list(trainer.episodes)
    out["collector"] = {k: th.as_tensor(v) for k, v in trainer.collector.state_dict().items()}
    return out


class Chain(ParallelEnv):
    """Two agents with Discrete(2) actions over 3-step episodes; state = one-hot of the step.

    Reward ``1[a0 == a1] + 0.5 t a0``; terminates after step 3. Snapshots for the oracle and resume.
    """

    metadata = {"name": "chain_v0"}

    def __init__(self):
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents = []
        self.state_space = spaces.Box(0.0, 1.0, (3,), np.float32)
        self._obs = spaces.Box(0.0, 1.0, (3,), np.float32)
        self._act = spaces.Discrete(2)
        self.t = 0

    def observation_space(self, agent):
        return self._obs

    def action_space(self, agent):
        return self._act

    def state(self):
        return np.eye(3, dtype=np.float32)[min(self.t, 2)]

    def obs_indices(self, agent):
        return np.arange(3)

    def get_env_state(self):
        return {"t": self.t, "running": bool(self.agents)}

    def set_env_state(self, snapshot):
        self.t = snapshot["t"]
        self.agents = list(self.possible_agents) if snapshot["running"] else []

    def reset(self, seed=None, options=None):
        self.t, self.agents = 0, list(self.possible_agents)
        return {a: self.state() for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        a0, a1 = int(actions["agent_0"]), int(actions["agent_1"])
        reward = float(a0 == a1) + 0.5 * self.t * a0
        self.t += 1
        done, agents = self.t >= 3, self.agents
        if done:
            self.agents = []
        obs = {a: self.state() for a in agents}
        return (
            obs,
            {a: reward for a in agents},
            {a: done for a in agents},
            {a: False for a in agents},
            {a: {} for a in agents},
        )


register("test/Chain-v0", Chain, override=True)


def chain_trainer(algo="mappo", **lookahead):
    models = agent_models(
        "test/Chain-v0", seed=0, n_steps=4, batch_size=8, n_epochs=2, policy_kwargs=dict(net_arch=[8])
    )
    config = LookaheadConfig.from_dict(
        {"model": "oracle", "warmup_steps": 0, "model_rollouts": 8, "model_horizon": 2, **lookahead}
    )
    return Trainer(
        "test/Chain-v0", models, algo, n_envs=2, seed=0, verbose=0, lookahead=config,
        critic_kwargs=dict(net_arch=[8], batch_size=8, n_epochs=2),
    )  # fmt: skip


A = np.array([[0.95, 0.10, 0.0, 0.0], [-0.10, 0.95, 0.0, 0.0], [0.0, 0.0, 0.90, 0.20], [0.0, 0.0, -0.20, 0.90]])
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


@functools.cache
def fitted(env_name: str, steps: int = 4000, members: int = 4, elites: int = 3, hidden: tuple = (64, 64)):
    """(env, buffer, dynamics) for a stub env, fitted on random transitions (cached across tests)."""
    env = {"linear": LinearEnv, "gather": GatherEnv}[env_name]()
    buffer = ReplayBuffer.for_env(env, capacity=10_000)
    buffer.collect(env, steps=steps, seed=0)
    dyn = DynamicsEnsemble.for_env(env, members=members, elites=elites, hidden=hidden, projection_hidden=(32,), seed=0)
    report = dyn.fit(buffer, max_epochs=150)
    return env, buffer, dyn, report


class Payload:
    """A pickle payload: unpickling it creates the file ``marker`` (what an attacker's code would do)."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))
