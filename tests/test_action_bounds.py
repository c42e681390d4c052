"""Gaussian means outside the Box action bounds: the ``actions/`` metric on hand-built means, the
actor-loss penalty (``mean_bound_coef``): its gradient, its wiring into the trainer, checkpoints and
validation."""

import importlib
import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import ConstantSchedule

from marl_lookahead.algos import Trainer, UpdateConfig, agent_models
from marl_lookahead.algos.action_bounds import bound_logs, mean_bound_penalty, mean_excess
from marl_lookahead.algos.rollout import AgentBatch, RolloutBatch
from stubs import Spaces, hetero_trainer

update_module = importlib.import_module("marl_lookahead.algos.update")


def linear_models(low, high):
    """Agent ``a``: 3-D obs, Box(low, high) actions, a linear Gaussian mean (``net_arch=[]``: mean =
    W obs + b); agent ``b``: Discrete actions (no bounds to measure)."""
    obs = {a: spaces.Box(-np.inf, np.inf, (3,), np.float32) for a in ("a", "b")}
    act = {"a": spaces.Box(np.array(low, np.float32), np.array(high, np.float32)), "b": spaces.Discrete(3)}
    return agent_models(Spaces(obs, act), seed=0, n_steps=2, policy_kwargs=dict(net_arch=[]))


def set_mean(model, weight, bias):
    with th.no_grad():
        model.policy.action_net.weight.copy_(th.tensor(weight, dtype=th.float32))
        model.policy.action_net.bias.copy_(th.tensor(bias, dtype=th.float32))


def batch_of(obs_a):
    """A (2, 2) batch whose agent ``a`` observations are ``obs_a`` (4 rows); the rest is filler."""
    obs_a = np.asarray(obs_a, np.float32).reshape(2, 2, 3)
    zeros = np.zeros((2, 2), np.float32)
    agents = {
        "a": AgentBatch(obs_a, obs_a, np.zeros((2, 2, 2), np.float32), zeros),
        "b": AgentBatch(obs_a, obs_a, np.zeros((2, 2), np.int64), zeros),
    }
    state = np.zeros((2, 2, 1), np.float32)
    return RolloutBatch(agents, state, state, zeros.astype(np.float64), zeros > 0, zeros > 0)


def test_bound_logs_measure_the_mean_outside_per_dimension_bounds_on_hand_built_means():
    models = linear_models(low=[-1.0, -2.0], high=[1.0, 0.25])
    set_mean(models["a"], [[1, 0, 0], [0, 0, 0]], [0.0, 0.5])  # mean = (x0, 0.5); dim 1 is 0.25 above high
    x0 = [-3.0, -0.5, 0.2, 1.5]
    batch = batch_of([[x, 7.0, -7.0] for x in x0])
    logs = bound_logs(models, batch)
    excess = [(2.0, 0.25), (0.0, 0.25), (0.0, 0.25), (0.5, 0.25)]  # below low by 2, inside, inside, above by 0.5
    assert set(logs) == {"a/mean_out_of_bounds", "a/mean_out_of_bounds_fraction"}  # no Box, no entry
    assert logs["a/mean_out_of_bounds"] == pytest.approx(np.mean([math.hypot(*e) for e in excess]), rel=1e-6)
    assert logs["a/mean_out_of_bounds_fraction"] == 1.0
    set_mean(models["a"], [[1, 0, 0], [0, 0, 0]], [0.0, 0.0])  # dim 1 inside: only rows 0 and 3 are out
    logs = bound_logs(models, batch, name="lookahead_mean")
    assert logs["a/lookahead_mean_out_of_bounds"] == pytest.approx((2.0 + 0.5) / 4, rel=1e-6)
    assert logs["a/lookahead_mean_out_of_bounds_fraction"] == 0.5


def test_mean_excess_is_zero_inside_and_the_distance_outside():
    mean = th.tensor([[0.0, 3.0], [-4.0, 1.0], [1.0, -1.0]])
    excess = mean_excess(mean, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    np.testing.assert_array_equal(excess, [[0, 2], [3, 0], [0, 0]])


def test_penalty_gradient_pushes_an_outside_mean_back_and_is_zero_inside():
    models = linear_models(low=[-1.0, -1.0], high=[1.0, 1.0])
    model, obs = models["a"], th.randn(5, 3)
    set_mean(model, np.zeros((2, 3)), [2.0, -3.0])  # 1 above high, 2 below low
    penalty = mean_bound_penalty(model, obs)
    assert penalty.item() == pytest.approx(0.5 * (1.0**2 + 2.0**2))
    penalty.backward()
    grad = model.policy.action_net.bias.grad
    np.testing.assert_allclose(grad, [1.0, -2.0], rtol=1e-6)  # descent lowers the first, raises the second
    model.policy.zero_grad()
    set_mean(model, np.zeros((2, 3)), [0.5, -0.5])
    penalty = mean_bound_penalty(model, obs)
    penalty.backward()
    assert penalty.item() == 0.0
    assert all(p.grad is None or not p.grad.any() for p in model.policy.parameters())
    assert float(mean_bound_penalty(models["b"], obs)) == 0.0  # Discrete actions: nothing to bound


def biased_trainer(coef, **kwargs):
    """A Hetero trainer whose Box agent starts with both means at +3 (2 outside the box), learning rate
    0.2 (Adam moves the bias by about that per step)."""
    trainer = hetero_trainer("happo", mean_bound_coef=coef, **kwargs)
    model = trainer.models["agent_0"]
    model.lr_schedule = ConstantSchedule(0.2)
    with th.no_grad():
        model.policy.action_net.bias.fill_(3.0)
    return trainer


def test_trainer_penalty_pulls_the_means_into_the_box_and_is_checkpointed(tmp_path):
    with biased_trainer(0.0) as plain, biased_trainer(5.0) as penalized:
        plain.learn(16 * 5)
        penalized.learn(16 * 5)
        out_plain = plain.last_iteration.actions["agent_0/mean_out_of_bounds"]
        out_penalized = penalized.last_iteration.actions["agent_0/mean_out_of_bounds"]
        assert out_plain > 2.0 and out_penalized < 0.5 * out_plain
        assert set(penalized.last_iteration.actions) == {
            "agent_0/mean_out_of_bounds", "agent_0/mean_out_of_bounds_fraction"
        }  # fmt: skip
        path = penalized.save(tmp_path / "ckpt")
    with Trainer.load(path, verbose=0) as resumed:
        assert resumed.on_policy_config.mean_bound_coef == 5.0


def test_zero_coefficient_never_computes_the_penalty(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the penalty was computed with mean_bound_coef=0")

    monkeypatch.setattr(update_module, "mean_bound_penalty", refuse)
    with biased_trainer(0.0) as trainer:
        trainer.learn(16 * 2)
    with biased_trainer(1.0) as trainer, pytest.raises(AssertionError, match="was computed"):
        trainer.learn(16)


def test_actions_metrics_are_logged_for_the_real_policies_and_pi_tilde(tmp_path):
    lookahead = dict(forecast="last_step", warmup_steps=0)  # pi~ = pi^k + (pi^k - pi^{k-1}), no RNG
    with biased_trainer(0.0, lookahead=lookahead, log_dir=str(tmp_path), log_formats=("csv",)) as trainer:
        trainer.learn(16 * 3)
        pi_tilde = trainer.forecast.extrapolate(trainer.models)  # the next iteration's pi~ (copies)
        trainer.learn(16)
        assert trainer.lookahead_logs["active"] == 1.0
        logged, batch = trainer.last_iteration.actions, trainer.last_iteration.batch
    assert logged == {**bound_logs(trainer.models, batch), **bound_logs(pi_tilde, batch, name="lookahead_mean")}
    assert logged["agent_0/lookahead_mean_out_of_bounds"] != logged["agent_0/mean_out_of_bounds"] > 0
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("mean_out_of_bounds", "mean_out_of_bounds_fraction", "lookahead_mean_out_of_bounds"):
        assert f"actions/agent_0/{key}" in header
    assert not any(h.startswith("actions/agent_1/") for h in header)  # Discrete actions


@pytest.mark.parametrize("coef", [-1.0, True, float("inf"), float("nan"), "0.1"])
def test_update_config_rejects_bad_coefficients(coef):
    with pytest.raises(ValueError, match=f"mean_bound_coef={coef!r} is not allowed; use a finite number >= 0"):
        UpdateConfig(mean_bound_coef=coef)


def test_a_lookahead_iteration_logs_the_bounds_from_the_distributions_it_already_computed(monkeypatch):
    """The probes take pi^{k+1}'s and pi~'s means from the forward passes of the step measurements, so
    the bound metric costs no forward pass of its own in a lookahead iteration."""
    bounds_module = importlib.import_module("marl_lookahead.algos.action_bounds")
    calls = []
    counted = bounds_module.action_distribution
    monkeypatch.setattr(bounds_module, "action_distribution", lambda *a, **k: calls.append(1) or counted(*a, **k))
    with biased_trainer(0.0, lookahead=dict(forecast="last_step", warmup_steps=0)) as trainer:
        trainer.learn(16 * 3)
        calls.clear()
        trainer.learn(16)
        assert trainer.lookahead_logs["active"] == 1.0
        assert "agent_0/lookahead_mean_out_of_bounds" in trainer.last_iteration.actions
    assert calls == []
    with biased_trainer(0.0) as trainer:  # plain iterations compute them here
        trainer.learn(16)
    assert calls
