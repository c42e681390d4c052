"""ProjectionNet h_phi(s, i) (paper eq. 18-19) on an env whose observations are not state gathers."""

import numpy as np
import pytest
import torch

from marl_lookahead.envs.toy import TwoVariable
from marl_lookahead.model import EnvSignature, ProjectionNet, ReplayBuffer
from stubs import LinearEnv


def test_projection_net_learns_nonlinear_observations():
    env = LinearEnv()
    buffer = ReplayBuffer.for_env(env, 5000)
    buffer.collect(env, steps=4000, seed=0)
    net = ProjectionNet(EnvSignature.from_env(env), hidden=(128, 128), seed=0)
    report = net.fit(buffer, max_epochs=80, batch_size=64, patience=10)
    assert report.holdout_mse < 0.02 and report.holdout_loss[-1] < report.holdout_loss[0]
    test = ReplayBuffer.for_env(env, 1000)
    test.collect(LinearEnv(), steps=1000, seed=9)
    data = test.all()
    predicted = net.predict(torch.as_tensor(data.next_state, dtype=torch.float64))
    for agent, dim in zip(env.possible_agents, (2, 3)):
        assert predicted[agent].shape == (1000, dim) and predicted[agent].dtype == torch.float64
        relative = ((predicted[agent].numpy() - data.next_obs[agent]) ** 2).mean(0) / data.next_obs[agent].var(0)
        assert np.all(relative < 0.05), (agent, relative)
    sampled = net.predict(torch.as_tensor(data.next_state), sample=True, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(sampled["agent_0"], predicted["agent_0"].float())


def test_constant_observations_are_reproduced_exactly():
    env = TwoVariable()
    buffer = ReplayBuffer.for_env(env, 100)
    buffer.collect(env, steps=50, seed=0)
    net = ProjectionNet(EnvSignature.from_env(env), hidden=(8,), seed=0)
    net.fit(buffer, max_epochs=2)
    obs = net.predict(torch.ones(3, 1))
    for agent in env.possible_agents:
        torch.testing.assert_close(obs[agent], torch.ones(3, 1), atol=1e-5, rtol=0)


def test_projection_bad_input():
    env = LinearEnv()
    net = ProjectionNet(EnvSignature.from_env(env), hidden=(8,))
    with pytest.raises(RuntimeError, match="ProjectionNet is not fitted yet"):
        net.predict(torch.zeros(1, 4))
    with pytest.raises(ValueError, match="replay buffer is empty"):
        net.fit(ReplayBuffer.for_env(env, 10))
    with pytest.raises(ValueError, match="the buffer does not match the projection net"):
        net.fit(ReplayBuffer.for_env(TwoVariable(), 10))
