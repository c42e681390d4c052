"""Faults of vectorized env copies: exceptions, hung and dead workers, NaN/inf numbers."""

import multiprocessing
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import ParallelEnv

import marl_lookahead as ml
from marl_lookahead.envs.errors import NonFiniteEnvError
from marl_lookahead.envs.registry import register
from marl_lookahead.envs.vector import EnvTimeoutError, EnvWorkerError


class Stub(ParallelEnv):
    """Two agents, 4-step episodes. The copy reset with seed ``bad`` misbehaves at its ``at``-th step
    (counted over its whole life): ``fault`` is "raise", "hang", "exit", "nan_obs", "nan_reward" or
    "inf_state"."""

    metadata = {"name": "stub_v0"}

    def __init__(self, fault="none", bad=1, at=2):
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents = []
        self.state_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self._obs = {a: spaces.Box(-np.inf, np.inf, (2,), np.float64) for a in self.possible_agents}
        self._act = {"agent_0": spaces.Box(-1, 1, (1,), np.float32), "agent_1": spaces.Discrete(3)}
        self.fault, self.bad, self.at = fault, bad, at
        self.copy, self.lifetime = None, 0

    def observation_space(self, agent):
        return self._obs[agent]

    def action_space(self, agent):
        return self._act[agent]

    def state(self):
        return np.array([self.x, self.t], dtype=np.float64)

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.copy = seed
        self.x, self.t, self.agents = 0.0, 0, list(self.possible_agents)
        return {a: self.state() for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        self.lifetime += 1
        self.t += 1
        self.x += float(actions["agent_0"][0]) + int(actions["agent_1"])
        obs = {a: self.state() for a in self.agents}
        reward = 1.0
        if self.copy == self.bad and self.lifetime == self.at:
            if self.fault == "raise":
                raise RuntimeError(f"boom in copy {self.copy}")
            if self.fault == "hang":
                time.sleep(3600)
            if self.fault == "exit":
                os._exit(3)
            if self.fault == "nan_obs":
                obs["agent_0"][0] = np.nan
            if self.fault == "nan_reward":
                reward = float("nan")
            if self.fault == "inf_state":
                self.x = np.inf
                obs = {a: self.state() for a in self.agents}
        done = self.t >= 4
        agents, self.agents = self.agents, [] if done else self.agents
        return (
            obs,
            {a: reward for a in agents},
            {a: False for a in agents},
            {a: done for a in agents},
            {a: {} for a in agents},
        )


register("test/Stub-v0", Stub, override=True)
ACTIONS = {"agent_0": np.full((3, 1), 0.5, np.float32), "agent_1": np.array([0, 1, 2])}


@pytest.fixture(autouse=True)
def no_hang():
    """Fail instead of hanging the test run."""

    def hung(*_):
        raise AssertionError("the vector env hung")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(30)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def workers():
    return [p for p in multiprocessing.active_children() if p.name.startswith("Worker<")]


def assert_gone(pids):
    deadline = time.monotonic() + 5
    while any(Path(f"/proc/{pid}").exists() for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not [pid for pid in pids if Path(f"/proc/{pid}").exists()], "worker processes (or zombies) remain"


@pytest.mark.parametrize("backend", ["sync", "async"])
def test_exception_in_a_copy_names_the_env_and_the_error(backend):
    vec = ml.make_vec("test/Stub-v0", 3, backend=backend, seed=0, fault="raise")
    pids = [p.pid for p in workers()]
    assert len(pids) == (3 if backend == "async" else 0)
    vec.reset()
    vec.step(ACTIONS)
    with pytest.raises(EnvWorkerError, match=r"env 1 raised RuntimeError in step: boom in copy 1") as error:
        vec.step(ACTIONS)
    assert error.value.index == 1
    if backend == "async":
        assert "boom in copy 1" in error.value.worker_traceback
    assert_gone(pids)
    vec.close()  # already closed: a no-op


def test_hung_worker_times_out_and_is_killed():
    vec = ml.make_vec("test/Stub-v0", 3, backend="async", seed=0, step_timeout=0.5, fault="hang")
    pids = [p.pid for p in workers()]
    vec.reset()
    vec.step(ACTIONS)
    start = time.monotonic()
    with pytest.raises(
        EnvTimeoutError,
        match=r"env worker\(s\) \[1\] did not answer step within "
        r"step_timeout=0.5 s",
    ) as error:
        vec.step(ACTIONS)
    assert time.monotonic() - start < 5 and error.value.indices == [1]
    assert_gone(pids)


def test_dead_worker_is_reported():
    vec = ml.make_vec("test/Stub-v0", 3, backend="async", seed=0, step_timeout=10, fault="exit")
    pids = [p.pid for p in workers()]
    vec.reset()
    vec.step(ACTIONS)
    with pytest.raises(EnvWorkerError, match=r"died during step: env 1 \(exit code 3\)"):
        vec.step(ACTIONS)
    assert_gone(pids)


@pytest.mark.parametrize("backend", ["sync", "async"])
def test_non_finite_obs_resets_the_copy_and_flags_the_step(backend):
    with ml.make_vec("test/Stub-v0", 3, backend=backend, seed=0, on_non_finite="reset", fault="nan_obs") as vec:
        vec.reset()
        *_, info = vec.step(ACTIONS)
        assert not info["non_finite"].any()
        obs, rewards, terminated, truncated, info = vec.step(ACTIONS)
        np.testing.assert_array_equal(info["non_finite"], [False, True, False])
        assert vec.non_finite_count == 1
        assert truncated[1] and not terminated[1] and info["done"][1]
        np.testing.assert_array_equal(info["state"][1], [0.0, 0.0])  # the new episode's first state
        for agent in vec.possible_agents:
            assert np.isfinite(obs[agent]).all() and np.isfinite(info["final_obs"][agent]).all()
        assert info["final_obs"]["agent_0"][1, 0] == 0.0  # the NaN entry, zeroed
        np.testing.assert_array_equal(info["state"][[0, 2], 1], [2, 2])  # the other copies go on
        *_, info = vec.step(ACTIONS)
        assert not info["non_finite"].any() and info["state"][1, 1] == 1


@pytest.mark.parametrize(
    "fault, what",
    [("nan_obs", "obs of agent_0"), ("nan_reward", "reward"), ("inf_state", "state, obs of agent_0, obs of agent_1")],
)
def test_non_finite_numbers_raise_naming_the_copy(fault, what):
    with ml.make_vec("test/Stub-v0", 3, seed=0, on_non_finite="raise", fault=fault) as vec:
        vec.reset()
        vec.step(ACTIONS)
        with pytest.raises(NonFiniteEnvError, match=rf"env 1 returned NaN/inf in its {what} after step") as error:
            vec.step(ACTIONS)
    assert error.value.index == 1


def test_non_finite_numbers_pass_by_default_but_are_flagged():
    with ml.make_vec("test/Stub-v0", 3, seed=0, fault="nan_reward") as vec:
        vec.reset()
        vec.step(ACTIONS)
        _, rewards, _, _, info = vec.step(ACTIONS)
        assert np.isnan(rewards[1]) and info["non_finite"].tolist() == [False, True, False]
        assert vec.non_finite_count == 1


def test_snapshots_of_envs_without_them_fail_without_breaking_the_workers():
    with ml.make_vec("test/Stub-v0", 2, backend="async", seed=0) as vec:
        vec.reset()
        with pytest.raises(ValueError, match=r"Stub has no get_env_state\(\)"):
            vec.get_env_states()
        vec.step({a: v[:2] for a, v in ACTIONS.items()})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"step_timeout": 1.0}, r"step_timeout=1.0 needs backend='async'"),
        (
            {"backend": "async", "step_timeout": -1},
            "step_timeout=-1 is not allowed; it must be a positive finite number or None",
        ),
        ({"on_non_finite": "skip"}, r"on_non_finite must be one of \('ignore', 'reset', 'raise'\), got 'skip'"),
    ],
)
def test_bad_fault_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ml.make_vec("test/Stub-v0", 2, **kwargs)


@pytest.mark.parametrize(
    "actions, message",
    [
        ({"agent_0": np.zeros((3, 1)), "agent_1": np.zeros(3, int), "agent_7": 0}, r"unknown agents \['agent_7'\]"),
        ({"agent_0": np.zeros((3, 2)), "agent_1": np.zeros(3, int)}, r"'agent_0'\] must have shape \(3, 1\)"),
        ({"agent_0": np.array([[0], [np.nan], [0]]), "agent_1": np.zeros(3, int)}, r"finite.*env 1 got"),
        ({"agent_0": np.zeros((3, 1)), "agent_1": np.array([0, 3, 1])}, r"integers in \[0, 3\); env 1 got 3"),
        ({"agent_0": np.zeros((3, 1)), "agent_1": np.array([0.5, 1, 1])}, r"integers in \[0, 3\), got float64"),
        ({"agent_0": np.full((3, 1), "a"), "agent_1": np.zeros(3, int)}, r"got dtype <U1"),
    ],
)
def test_bad_actions_are_refused_before_any_copy_sees_them(actions, message):
    with ml.make_vec("test/Stub-v0", 3, backend="async", seed=0) as vec:
        vec.reset()
        with pytest.raises(ValueError, match=message):
            vec.step(actions)
        vec.step(ACTIONS)  # the workers are unharmed
