"""Gradients by hand (algos/mlp_grad.py, actor_loss.gaussian_surrogate_grads, the critic's fit) against
autograd's on the same losses: every term, the stacked form, and whole updates with either path."""

import copy

import numpy as np
import pytest
import torch as th
from torch import nn

from marl_lookahead.algos import UpdateConfig, stacked_update, update_in_place
from marl_lookahead.algos import update as update_module
from marl_lookahead.algos.action_bounds import bound_penalty
from marl_lookahead.algos.actor_loss import (
    AgentSamples,
    clipped_surrogate,
    gaussian_actor_mlp,
    gaussian_loss_and_grads,
    gaussian_surrogate_grads,
)
from marl_lookahead.algos.critic import CentralCritic
from marl_lookahead.algos.mlp_grad import Mlp
from marl_lookahead.algos.policies import gaussian_log_prob_and_entropy
from marl_lookahead.algos.update import _actor_loss, _train_actor
from marl_lookahead.algos.utils import EpochShuffles
from test_stacked_update import same_shaped_models
from test_update import actor_params, make_batch, make_critic, make_models


@pytest.mark.parametrize("activation", [nn.ReLU, nn.Tanh])
def test_mlp_backward_equals_autograd(activation):
    th.manual_seed(0)
    net = nn.Sequential(nn.Linear(5, 7), activation(), nn.Linear(7, 6), activation(), nn.Linear(6, 3))
    x, upstream = th.randn(11, 5), th.randn(11, 3)
    mlp = Mlp.of(list(net))
    out, inputs = mlp.forward(x)
    assert th.equal(out, net(x))  # the modules' own arithmetic
    expected = th.autograd.grad((net(x) * upstream).sum(), list(net.parameters()))
    mlp.backward(inputs, upstream)
    for parameter, grad in zip(net.parameters(), expected):
        th.testing.assert_close(parameter.grad, grad, rtol=1e-5, atol=1e-6)


def test_stacked_mlp_backward_equals_autograd():
    th.manual_seed(0)
    layers = [(th.randn(2, 6, 4, requires_grad=True), th.randn(2, 1, 6, requires_grad=True)), nn.Tanh()]
    layers.append((th.randn(2, 3, 6, requires_grad=True), th.randn(2, 1, 3, requires_grad=True)))
    x, upstream = th.randn(2, 9, 4), th.randn(2, 9, 3)
    tensors = [t for layer in layers if isinstance(layer, tuple) for t in layer]
    h = th.tanh(th.baddbmm(layers[0][1], x, layers[0][0].transpose(1, 2)))
    out = th.baddbmm(layers[2][1], h, layers[2][0].transpose(1, 2))
    expected = th.autograd.grad((out * upstream).sum(), tensors)
    mlp = Mlp.of(layers)
    mine, inputs = mlp.forward(x)
    assert th.equal(mine, out.detach())
    mlp.backward(inputs, upstream)
    for tensor, grad in zip(tensors, expected):
        th.testing.assert_close(tensor.grad, grad, rtol=1e-5, atol=1e-5)


def test_mlp_of_refuses_what_it_cannot_differentiate():
    assert Mlp.of([nn.Linear(3, 4), nn.ELU(), nn.Linear(4, 2)]) is None
    assert Mlp.of([nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 4), nn.Tanh(), nn.Linear(4, 2)]) is None
    assert Mlp.of([nn.Linear(3, 4), nn.ReLU()]) is None
    assert Mlp.of([nn.Linear(3, 2)]) is not None
    with pytest.raises(ValueError, match="activation=ELU"):
        Mlp([], nn.ELU)
    assert (
        gaussian_actor_mlp(make_models(n_agents=1, policy_kwargs=dict(net_arch=[8], activation_fn=nn.ELU))["agent_0"])
        is None
    )


def rows_with_every_case(n, action_dim, seed=0):
    """Minibatch rows whose ratios fall inside, above and below the clip range (both advantage signs),
    with weights and factors away from 1 and one row beyond MAX_LOG_RATIO."""
    g = th.Generator().manual_seed(seed)
    obs = th.randn(n, 3, generator=g)
    actions = 1.5 * th.randn(n, action_dim, generator=g)
    return obs, actions, g


@pytest.mark.parametrize("bound_coef", [0.0, 0.7])
def test_gaussian_loss_and_grads_equal_autograd(bound_coef):
    model = make_models(n_agents=1, policy_kwargs=dict(net_arch=[16, 16]))["agent_0"]
    model.ent_coef = 0.05
    with th.no_grad():  # means outside the box, so the penalty is active
        model.policy.action_net.bias.fill_(1.3)
        model.policy.log_std.copy_(th.tensor([-0.3, 0.4]))
    n = 64
    obs, actions, g = rows_with_every_case(n, 2)
    with th.no_grad():
        logp = gaussian_log_prob_and_entropy(
            model.policy.action_net(model.policy.mlp_extractor.forward_actor(obs)), model.policy.log_std, actions
        )[0]
    ref_logp = logp + 0.4 * th.randn(n, generator=g)  # ratios on both sides of [1 - eps, 1 + eps]
    ref_logp[0] = logp[0] - 60.0  # log r = 60 > MAX_LOG_RATIO: this row's gradient is dropped
    rows = AgentSamples(
        obs, actions, ref_logp, th.rand(n, generator=g) + 0.5, th.rand(n, generator=g) + 0.5, th.randn(n, generator=g)
    )
    ratio = th.exp(logp - ref_logp)
    assert ((ratio > 1.2) & (rows.advantages > 0)).any() and ((ratio < 0.8) & (rows.advantages < 0)).any()
    parameters = [p for p in model.policy.parameters()]
    expected_terms = _actor_loss(model, rows, 0.2, None, bound_coef)
    expected = th.autograd.grad(expected_terms[0], parameters, allow_unused=True)
    terms = gaussian_loss_and_grads(gaussian_actor_mlp(model), model, rows, 0.2, bound_coef)
    for mine, theirs in zip(terms, expected_terms):
        th.testing.assert_close(mine, theirs.detach(), rtol=1e-5, atol=1e-6)
    for parameter, grad in zip(parameters, expected):
        if grad is None:  # the SB3 value net: not the actor's
            assert parameter.grad is None
        else:
            th.testing.assert_close(parameter.grad, grad, rtol=1e-4, atol=1e-6)


def test_stacked_gaussian_surrogate_grads_equal_autograd():
    g = th.Generator().manual_seed(3)
    a, n, d = 2, 40, 3
    mean = (1.2 * th.randn(a, n, d, generator=g)).requires_grad_(True)
    log_std = (0.3 * th.randn(a, 1, d, generator=g)).requires_grad_(True)
    actions = th.randn(a, n, d, generator=g)
    with th.no_grad():
        logp = gaussian_log_prob_and_entropy(mean, log_std, actions)[0]
    rows = AgentSamples(
        th.zeros(a, n, 1), actions, logp + 0.4 * th.randn(a, n, generator=g), th.rand(a, n, generator=g) + 0.5,
        th.rand(a, n, generator=g) + 0.5, th.randn(a, n, generator=g),
    )  # fmt: skip
    low, high = -np.ones((a, 1, d), np.float32), np.ones((a, 1, d), np.float32)
    logp, entropy = gaussian_log_prob_and_entropy(mean, log_std, actions)
    loss = clipped_surrogate(logp, rows, 0.2)[0] - 0.01 * entropy[:, 0] + 0.5 * bound_penalty(mean, low, high)
    expected = th.autograd.grad(loss.sum(), [mean, log_std])
    terms, grads = gaussian_surrogate_grads(mean.detach(), log_std.detach(), rows, 0.2, 0.01, 0.5, low, high)
    th.testing.assert_close(terms[0], loss.detach(), rtol=1e-6, atol=1e-6)
    for mine, theirs in zip(grads, expected):
        th.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("activation", [nn.ReLU, nn.Tanh])
def test_an_actor_update_by_hand_equals_autograds(activation, monkeypatch):
    """Several epochs of minibatch steps (clipping of ratios and of the gradient norm active), once with
    the gradients by hand and once through autograd: the same weights up to float rounding."""
    models = make_models(
        n_agents=1, n_epochs=3, batch_size=16, learning_rate=3e-3, max_grad_norm=0.3,
        policy_kwargs=dict(net_arch=[16, 16], activation_fn=activation),
    )  # fmt: skip
    model = models["agent_0"]
    model._current_progress_remaining = 1.0
    other = copy.deepcopy(model)
    obs, actions, g = rows_with_every_case(64, 2, seed=1)
    with th.no_grad():
        logp = other.policy.get_distribution(obs).log_prob(actions)
    rows = AgentSamples(obs, actions, logp, th.ones(64), th.rand(64, generator=g) + 0.5, th.randn(64, generator=g))
    stats = _train_actor("agent_0", model, rows, EpochShuffles(np.random.default_rng(0)), mean_bound_coef=0.3)
    monkeypatch.setattr(update_module, "gaussian_actor_mlp", lambda model: None)
    expected = _train_actor("agent_0", other, rows, EpochShuffles(np.random.default_rng(0)), mean_bound_coef=0.3)
    assert stats["clip_fraction"] > 0
    for key, value in actor_params(other).items():
        th.testing.assert_close(actor_params(model)[key], value, rtol=1e-4, atol=1e-5, msg=key)
    for name in ("policy_loss", "entropy", "clip_fraction"):
        assert stats[name] == pytest.approx(expected[name], rel=1e-4, abs=1e-6)


@pytest.mark.parametrize(
    "settings", [{}, {"huber_delta": 0.5}, {"clip_range_vf": 0.05}, {"huber_delta": 0.5, "clip_range_vf": 0.05}]
)
def test_critic_gradients_by_hand_equal_autograd(settings):
    th.manual_seed(0)
    critic = CentralCritic(6, net_arch=[12, 12], activation="tanh", **settings)
    x, y = th.randn(50, 6), 2 * th.randn(50)
    old = critic(x).detach() + 0.1 * th.randn(50)  # some predictions outside the clip range of old
    pred = critic(x)
    loss = critic._loss(pred - y)
    if "clip_range_vf" in settings:
        clipped = old + (pred - old).clamp(-0.05, 0.05)
        loss = th.maximum(loss, critic._loss(clipped - y))
    expected = th.autograd.grad(loss.mean(), list(critic.net.parameters()))
    mine = critic._loss_and_grads(Mlp.of(list(critic.net)), x, y, old)
    th.testing.assert_close(mine, loss.mean().detach())
    for parameter, grad in zip(critic.net.parameters(), expected):
        th.testing.assert_close(parameter.grad, grad, rtol=1e-5, atol=1e-6)


def test_mappos_stacked_update_by_hand_equals_autograds(monkeypatch):
    by_hand = same_shaped_models()
    autograd = copy.deepcopy(by_hand)
    batch = make_batch(by_hand, behaviour_noise=0.1)
    config = UpdateConfig("mappo", mean_bound_coef=10.0)
    stats = update_in_place(by_hand, make_critic(), batch, config, np.random.default_rng(0))[1]
    monkeypatch.setattr(stacked_update, "Mlp", type("NoMlp", (), {"of": staticmethod(lambda layers: None)}))
    expected = update_in_place(autograd, make_critic(), batch, config, np.random.default_rng(0))[1]
    for agent in by_hand:
        assert stats.agents[agent]["clip_fraction"] > 0
        for key, value in actor_params(autograd[agent]).items():
            th.testing.assert_close(actor_params(by_hand[agent])[key], value, rtol=1e-4, atol=1e-5, msg=key)
        for key, value in expected.agents[agent].items():
            assert stats.agents[agent][key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
