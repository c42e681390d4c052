"""One conformance test of the vector-env contract (:mod:`marl_lookahead.envs.contract`) run against every
vector env: sync, async and ray copies of a masked toy game, the native MA-MuJoCo vector env, SMAX's, and
the learned-model twin of the masked toy game (the lookahead's rollouts step it)."""

import importlib.util

import numpy as np
import pytest

import marl_lookahead as ml
from marl_lookahead.envs.contract import STEP_INFO_KEYS, VectorEnv
from marl_lookahead.envs.toy import MaskedLanes
from marl_lookahead.model import BatchedModelEnv, DynamicsEnsemble, ModelVecEnv, ReplayBuffer

N = 3
CASES = {
    "sync": ("toy/MaskedLanes-v0", dict(backend="sync")),
    "async": ("toy/MaskedLanes-v0", dict(backend="async")),
    "ray": ("toy/MaskedLanes-v0", dict(backend="ray", envs_per_actor=2)),
    "native-mamujoco": ("mamujoco/HalfCheetah-2x3-v0", dict(backend="native", max_episode_steps=2)),
    "native-smax": ("smax/3m-v0", dict(backend="native", max_steps=2)),
    "model-twin": (None, {}),
}


def model_twin(n):
    """The twin of the masked toy game (its mask rule, exact observation gathers), two-step trajectories."""
    env = MaskedLanes()
    buffer = ReplayBuffer.for_env(env, 200, masks=True)
    buffer.collect(env, steps=200, seed=0)
    dynamics = DynamicsEnsemble.for_env(env, members=2, elites=1, hidden=(16,), seed=0)
    dynamics.fit(buffer, max_epochs=2)
    return ModelVecEnv(BatchedModelEnv(env, dynamics, buffer, horizon=2, batch_size=n, seed=5))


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
    vec = model_twin(N) if case == "model-twin" else ml.make_vec(env_id, N, seed=5, **kwargs)
    try:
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
        assert vec.non_finite_count == 0 and vec.on_non_finite in ("ignore", "reset", "raise")
        if case == "model-twin":  # its rows start from buffer states: no snapshots, as the contract allows
            with pytest.raises(ValueError, match="no get_env_state"):
                vec.get_env_states()
            return
        snapshots = vec.get_env_states()
        assert len(snapshots) == N
        actions = random_actions(vec, info, np.random.default_rng(1))
        first = vec.step(actions)
        vec.set_env_states(snapshots)
        again = vec.step(actions)
        for a, b in zip(first[1:4], again[1:4]):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(first[4]["state"], again[4]["state"])
    finally:
        vec.close()


def test_the_trainer_and_the_collector_rely_on_the_contract_instead_of_probing():
    import ast
    import inspect

    from marl_lookahead.algos import rollout, trainer

    for module in (rollout, trainer):
        probes = [
            ast.unparse(node)
            for node in ast.walk(ast.parse(inspect.getsource(module)))
            if isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in ("getattr", "hasattr")
            and "env" in ast.unparse(node.args[0])
        ]
        assert probes == [], module.__name__
