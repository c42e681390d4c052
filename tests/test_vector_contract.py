"""One conformance test of the vector-env contract (:mod:`marl_lookahead.envs.contract`) run against every
backend: sync, async and ray copies of a masked toy game, the native MA-MuJoCo vector env and SMAX's."""

import importlib.util

import numpy as np
import pytest

import marl_lookahead as ml
from marl_lookahead.envs.contract import STEP_INFO_KEYS, VectorEnv

N = 3
CASES = {
    "sync": ("toy/MaskedLanes-v0", dict(backend="sync")),
    "async": ("toy/MaskedLanes-v0", dict(backend="async")),
    "ray": ("toy/MaskedLanes-v0", dict(backend="ray", envs_per_actor=2)),
    "native-mamujoco": ("mamujoco/HalfCheetah-2x3-v0", dict(backend="native", max_episode_steps=2)),
    "native-smax": ("smax/3m-v0", dict(backend="native", max_steps=2)),
}


def random_actions(vec, info, rng):
    """An allowed random action per agent and copy (under the masks where the env has them)."""
    actions = {}
    for agent in vec.possible_agents:
        space = vec.action_space(agent)
        if vec.has_action_masks:
            actions[agent] = np.array([rng.choice(np.flatnonzero(m)) for m in info["action_masks"][agent]])
        else:
            actions[agent] = rng.uniform(space.low, space.high, (vec.num_envs, *space.shape)).astype(space.dtype)
    return actions


def check_batch(vec, obs, info):
    assert set(obs) == set(vec.possible_agents)
    for agent in vec.possible_agents:
        assert obs[agent].shape == (vec.num_envs, *vec.observation_space(agent).shape), agent
    assert info["state"].shape == (vec.num_envs, *vec.state_space.shape)
    assert info["non_finite"].shape == (vec.num_envs,) and info["non_finite"].dtype == bool
    assert ("action_masks" in info) == vec.has_action_masks
    if vec.has_action_masks:
        for agent in vec.possible_agents:
            masks = info["action_masks"][agent]
            assert masks.shape == (vec.num_envs, vec.action_space(agent).n) and masks.dtype == bool
            assert masks.any(axis=1).all()


@pytest.mark.parametrize("case", list(CASES))
def test_backend_implements_the_vector_env_contract(case, request):
    env_id, kwargs = CASES[case]
    if case == "ray":
        request.getfixturevalue("ray_address")
    if case == "native-smax" and importlib.util.find_spec("jaxmarl") is None:
        pytest.skip("SMAX needs jaxmarl + jax: run `make test-smax`")
    with ml.make_vec(env_id, N, seed=5, **kwargs) as vec:
        assert isinstance(vec, VectorEnv) and vec.num_envs == N
        obs, info = vec.reset(seed=5)
        check_batch(vec, obs, info)
        rng, ends = np.random.default_rng(0), 0
        for _ in range(4):  # two-step episodes: the copies auto-reset every other step
            obs, rewards, terminated, truncated, info = vec.step(random_actions(vec, info, rng))
            check_batch(vec, obs, info)
            assert set(STEP_INFO_KEYS) <= set(info)
            for array in (rewards, terminated, truncated, info["done"], info["episode_success"]):
                assert array.shape == (N,)
            np.testing.assert_array_equal(info["done"], terminated | truncated)
            assert info["final_state"].shape == info["state"].shape
            running = ~info["done"]  # final obs / state equal the returned ones where nothing ended
            np.testing.assert_array_equal(info["final_state"][running], info["state"][running])
            for agent in vec.possible_agents:
                assert info["final_obs"][agent].shape == obs[agent].shape
                np.testing.assert_array_equal(info["final_obs"][agent][running], obs[agent][running])
            assert np.isnan(info["episode_success"][running]).all()
            ends += int(info["done"].sum())
        assert ends >= N  # every copy ended (and auto-reset) at least once
        snapshots = vec.get_env_states()
        assert len(snapshots) == N
        actions = random_actions(vec, info, np.random.default_rng(1))
        first = vec.step(actions)
        vec.set_env_states(snapshots)
        again = vec.step(actions)
        for a, b in zip(first[1:4], again[1:4]):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(first[4]["state"], again[4]["state"])
