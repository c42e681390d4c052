"""The model twin on MA-MuJoCo: fit quality on HalfCheetah 2x3, termination on Hopper 3x1, exact gathers."""

import functools

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test

import marl_lookahead as ml
from marl_lookahead.model import BatchedModelEnv, DynamicsEnsemble, ModelParallelEnv, ModelStep, ReplayBuffer

CHEETAH, HOPPER = "mamujoco/HalfCheetah-2x3-v0", "mamujoco/Hopper-3x1-v0"


@functools.cache
def _cheetah_buffer(steps: int = 20_000) -> tuple:
    env = ml.make(CHEETAH)
    buffer = ReplayBuffer.for_env(env, capacity=steps)
    buffer.collect(env, policy=None, steps=steps, seed=0)
    return env, buffer


def _check_fit(report):
    assert report.state_mse < 0.1, report.state_mse  # explains > 90% of the variance of Delta s
    assert report.reward_r2 > 0.9, report.reward_r2
    nll = report.holdout_loss  # before training, then after each epoch
    assert all(b < a for a, b in zip(nll[:6], nll[1:7])) and nll[-1] < nll[3]


def test_halfcheetah_one_step_model_on_20k_random_transitions():
    env, buffer = _cheetah_buffer()
    dyn = DynamicsEnsemble.for_env(env, members=3, elites=2, hidden=(200, 200, 200), seed=0)
    report = dyn.fit(buffer, max_epochs=10)
    _check_fit(report)
    twin = ModelParallelEnv(env, dyn, buffer, horizon=10, seed=0)
    parallel_api_test(twin, num_cycles=20)


@pytest.mark.slow
def test_halfcheetah_issue_configuration_with_early_stopping():
    env, buffer = _cheetah_buffer()
    dyn = DynamicsEnsemble.for_env(env, members=7, elites=5, hidden=(200, 200, 200, 200), seed=0)
    report = dyn.fit(buffer, holdout=0.1)
    _check_fit(report)
    assert report.stopped_early


def _real_transitions(env_id: str, steps: int, seed: int):
    """float64 (states, actions, next states, next obs, terminated) of random play in the real env."""
    env = ml.make(env_id)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(seed + i)
    env.reset(seed=seed)
    rows = []
    for _ in range(steps):
        state = env.state()
        actions = {a: env.action_space(a).sample() for a in env.possible_agents}
        next_obs, _, terminations, truncations, _ = env.step(actions)
        rows.append((state, actions, env.state(), next_obs, terminations[env.possible_agents[0]]))
        if not env.agents:
            env.reset()
    states, actions, next_states, next_obs, terminated = zip(*rows)
    stack = lambda dicts: {a: np.stack([d[a] for d in dicts]) for a in env.possible_agents}  # noqa: E731
    return env, np.stack(states), stack(actions), np.stack(next_states), stack(next_obs), np.array(terminated)


def _oracle_twin(env, states, next_states, batch):
    """A float64 batched twin whose ensemble predicts exactly ``next_states`` (a stub member)."""
    buffer = ReplayBuffer.for_env(env, len(states))
    zeros_obs = {a: np.zeros((len(states), env.observation_space(a).shape[0])) for a in env.possible_agents}
    zeros_act = {a: np.zeros((len(states), env.action_space(a).shape[0])) for a in env.possible_agents}
    buffer.add_batch(
        states,
        zeros_obs,
        zeros_act,
        np.zeros(len(states)),
        next_states,
        zeros_obs,
        np.zeros(len(states), bool),
        np.zeros(len(states), bool),
    )
    dyn = DynamicsEnsemble.for_env(env, members=1, elites=1, hidden=(4,))
    dyn.fit(buffer, max_steps=1)
    truth = torch.as_tensor(next_states)
    dyn.step = lambda s, a, sample=True, generator=None: ModelStep(
        truth.clone(), torch.zeros(len(s)), torch.zeros(len(s))
    )
    twin = BatchedModelEnv(env, dyn, buffer, horizon=100, batch_size=batch, dtype=torch.float64)
    twin.reset(start_states=states)
    return twin


def test_hopper_termination_agrees_with_the_real_env():
    env, states, actions, next_states, _, terminated = _real_transitions(HOPPER, 1500, seed=0)
    assert terminated.sum() >= 20
    np.testing.assert_array_equal(env.is_terminal(next_states), terminated)
    twin = _oracle_twin(env, states, next_states, len(states))
    _, _, twin_terminated, truncated, info = twin.step({a: torch.as_tensor(v) for a, v in actions.items()})
    np.testing.assert_array_equal(twin_terminated.numpy(), terminated)
    assert not bool(truncated.any()) and not bool(info["clipped"].any())


def test_halfcheetah_gathered_obs_equal_the_real_obs_given_the_true_next_state():
    env, states, actions, next_states, next_obs, _ = _real_transitions(CHEETAH, 300, seed=1)
    twin = _oracle_twin(env, states, next_states, len(states))
    _, _, _, _, info = twin.step({a: torch.as_tensor(v) for a, v in actions.items()})
    for agent in env.possible_agents:
        np.testing.assert_array_equal(info["final_obs"][agent].numpy(), next_obs[agent])
