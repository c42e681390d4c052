"""Batched actor forward passes give the per-agent path's actions and log-probs (float32 rounding aside)."""

import numpy as np
import pytest
import torch as th

from marl_lookahead.algos import Trainer, agent_models
from marl_lookahead.algos.batched import BatchedActors
from marl_lookahead.algos.rollout import sample_actions


def _obs(env_id, models, n, seed=0):
    rng = np.random.default_rng(seed)
    return {a: rng.normal(size=(n, *m.observation_space.shape)) for a, m in models.items()}


def _both(models, obs, deterministic=False):
    """(per-agent, batched) samples from the same torch RNG state, and the RNG states after each."""
    th.manual_seed(5)
    reference = sample_actions(models, obs, deterministic=deterministic)
    after_reference = th.rand(3)
    th.manual_seed(5)
    batched = BatchedActors(models).sample(obs, deterministic=deterministic)
    return reference, batched, after_reference, th.rand(3)


def _assert_close(reference, batched):
    for ours, theirs in zip(batched, reference):
        assert ours.keys() == theirs.keys()
        for agent in theirs:
            assert ours[agent].shape == theirs[agent].shape and ours[agent].dtype == theirs[agent].dtype
            np.testing.assert_allclose(ours[agent], theirs[agent], rtol=1e-5, atol=1e-5, err_msg=agent)


@pytest.mark.parametrize("deterministic", [False, True])
def test_same_shaped_actors_run_batched_with_the_per_agent_numbers(deterministic):
    env_id = "mamujoco/HalfCheetah-6x1-v0"  # obs sizes 9, 9, 8, 9, 9, 8: two groups
    models = agent_models(env_id, seed=0, policy_kwargs=dict(net_arch=[32, 32]))
    actors = BatchedActors(models)
    assert actors.groups == [["agent_0", "agent_1", "agent_3", "agent_4"], ["agent_2", "agent_5"]]
    reference, batched, rng_reference, rng_batched = _both(models, _obs(env_id, models, 20), deterministic)
    _assert_close(reference, batched)
    assert th.equal(rng_reference, rng_batched)  # the torch RNG was drawn exactly as by the per-agent path


def test_other_shapes_fall_back_to_their_own_call_and_discrete_actors_batch_too():
    env_id = "mamujoco/HalfCheetah-2x3-v0"
    models = agent_models(env_id, seed=0, policy_kwargs=dict(net_arch=[16]))
    models["agent_1"] = agent_models(env_id, seed=1, policy_kwargs=dict(net_arch=[8, 8]))["agent_1"]
    assert BatchedActors(models).groups == []
    reference, batched, rng_reference, rng_batched = _both(models, _obs(env_id, models, 7))
    for ours, theirs in zip(batched, reference):  # no group: exactly the per-agent path
        for agent in theirs:
            np.testing.assert_array_equal(ours[agent], theirs[agent])
    assert th.equal(rng_reference, rng_batched)
    discrete = agent_models("toy/CookPurchaser-v0", seed=0, policy_kwargs=dict(net_arch=[8]))
    assert BatchedActors(discrete).groups == [list(discrete)]
    obs = _obs("toy/CookPurchaser-v0", discrete, 6)
    _assert_close(*_both(discrete, obs)[:2])


def test_refresh_takes_the_agents_current_weights():
    env_id = "mamujoco/HalfCheetah-2x3-v0"
    models = agent_models(env_id, seed=0, policy_kwargs=dict(net_arch=[16]))
    actors = BatchedActors(models)
    obs = _obs(env_id, models, 5)
    with th.no_grad():
        models["agent_0"].policy.action_net.bias += 0.5  # an "update"
    actors.refresh()
    th.manual_seed(1)
    reference = sample_actions(models, obs, deterministic=True)
    _assert_close(reference, actors.sample(obs, deterministic=True))


def test_trainer_with_batched_actors_trains_and_records_the_option(tmp_path):
    env_id = "mamujoco/HalfCheetah-2x3-v0"
    models = agent_models(env_id, seed=0, n_steps=8, batch_size=16, policy_kwargs=dict(net_arch=[8]))
    with Trainer(
        env_id, models, "happo", n_envs=2, seed=0, verbose=0, batched_actors=True, critic_kwargs={"net_arch": [8]}
    ) as trainer:
        trainer.learn(16)
        assert trainer.collector.batched_actors
        assert np.isfinite(trainer.evaluate(n_episodes=1)["mean_return"])
        trainer.save(tmp_path / "ckpt")
    with Trainer.load(tmp_path / "ckpt", verbose=0) as resumed:
        assert resumed.batched_actors
