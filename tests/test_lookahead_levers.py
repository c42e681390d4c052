"""The lookahead's denoising levers and noise-floor diagnostics (issue 14): shared HAPPO order, first
agent at pi^k, K-averaging and the scale alpha, the lookahead critic copy, alpha*, the floor, the
lookahead hyperparameters, the twin-free ``forecast="last_step"`` control, validation,
``LookaheadConfig.without_levers()`` and the grl2 regime."""

import copy
import importlib
import math
import re

import numpy as np
import pytest
import torch as th

from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models, presets
from marl_lookahead.algos.critic import CentralCritic
from marl_lookahead.algos.diagnostics import (
    best_scale,
    cosine,
    floor_logs,
    inner,
    split_by_env,
    step_logs,
    step_rows,
    steps,
)
from marl_lookahead.algos.forecast import interpolate_policies
from marl_lookahead.algos.lookahead import average_policies
from marl_lookahead.algos.lookahead_config import AutoScale, ExperimentalLevers, ProbeConfig, TwinConfig
from marl_lookahead.algos.policies import clone_models
from marl_lookahead.algos.presets import default_regime, preset_regimes
from marl_lookahead.algos.probes import floor_policies
from marl_lookahead.algos.rollout import RolloutBatch
from marl_lookahead.algos.twin_free import LastStep
from marl_lookahead.algos.update import _agent_tensors, _log_prob
from stubs import assert_same_state, chain_trainer, state_of, toy_trainer

trainer_module = importlib.import_module("marl_lookahead.algos.trainer")
lookahead_module = importlib.import_module("marl_lookahead.algos.lookahead")
diagnostics_module = importlib.import_module("marl_lookahead.algos.diagnostics")


def record(monkeypatch):
    """Every psi call of the lookahead pass and the real pass: its role, order, batch, start / result
    policies (copies), the start models' hyperparameters and the critic it read."""
    calls = []
    original = trainer_module.update_in_place

    def wrapped(start, critic, batch, config, rng, train_critic=True, order=None):
        call = dict(lookahead=not train_critic, batch=copy.deepcopy(batch), critic=critic)
        call["start"] = {a: copy.deepcopy(m.policy) for a, m in start.items()}
        call["hyper"] = {a: (m.n_epochs, m.batch_size, m.lr_schedule(1.0), m.clip_range(1.0)) for a, m in start.items()}
        new, stats = original(start, critic, batch, config, rng, train_critic, order)
        call["new"], call["order"] = {a: copy.deepcopy(m.policy) for a, m in new.items()}, stats.order
        calls.append(call)
        return new, stats

    monkeypatch.setattr(trainer_module, "update_in_place", wrapped)
    monkeypatch.setattr(lookahead_module, "update_in_place", wrapped)
    return calls


def iterations(calls):
    """Group the calls into iterations (each ends with its real update)."""
    out, current = [], []
    for call in calls:
        current.append(call)
        if not call["lookahead"]:
            out.append(current)
            current = []
    return out


def behaviour_log_prob(policy, batch, agent):
    """log mu(a|o) of the batch's actions under ``policy`` (an SB3 policy, wrapped as a model)."""

    class Model:
        pass

    model = Model()
    model.policy, model.action_space = policy, policy.action_space
    obs, actions, _, mask = _agent_tensors(model, batch, agent)
    return _log_prob(model, obs, actions, mask).numpy()


def real_batch_log_prob(batch, agent):
    return batch.agents[agent].log_prob.reshape(-1)


# ------------------------------------------------------------------------------ HAPPO order
def test_shared_order_is_the_same_in_the_lookahead_and_the_real_pass(monkeypatch):
    calls = record(monkeypatch)
    with chain_trainer("happo", shared_order=True) as trainer:
        trainer.learn(48)
    active = [it for it in iterations(calls) if len(it) == 2]
    assert len(active) >= 5
    assert all(it[0]["order"] == it[1]["order"] for it in active)
    assert len({tuple(it[0]["order"]) for it in active}) == 2  # still a fresh random order per iteration


def test_without_shared_order_the_passes_draw_their_own_orders(monkeypatch):
    calls = record(monkeypatch)
    with chain_trainer("happo") as trainer:
        trainer.learn(48)
    assert any(it[0]["order"] != it[1]["order"] for it in iterations(calls) if len(it) == 2)


def test_first_agent_start_samples_the_first_agent_with_pi_k(monkeypatch):
    calls = record(monkeypatch)
    with chain_trainer("happo", shared_order=True, first_agent="start") as trainer:
        trainer.learn(32)
        logs = trainer.lookahead_logs
    last_first = calls[-1]["order"][0]  # its predictor is pi^k itself: no gain, whatever the real step
    assert logs[f"{last_first}/kl_gain"] == 0.0 and logs[f"{last_first}/kl_new_start"] > 0
    for lookahead, real in (it for it in iterations(calls) if len(it) == 2):
        first, second = real["order"]
        batch = real["batch"]
        np.testing.assert_allclose(  # the first agent acted with pi^k, the real pass's start
            real_batch_log_prob(batch, first), behaviour_log_prob(real["start"][first], batch, first),
            atol=1e-6,
        )  # fmt: skip
        np.testing.assert_allclose(  # the others with pi~, the lookahead pass's result
            real_batch_log_prob(batch, second), behaviour_log_prob(lookahead["new"][second], batch, second),
            atol=1e-6,
        )  # fmt: skip
        tilde = behaviour_log_prob(lookahead["new"][first], batch, first)
        assert not np.allclose(real_batch_log_prob(batch, first), tilde)


@pytest.mark.parametrize("algo", ["mappo", "ippo"])
def test_order_options_are_refused_without_happo(algo):
    with pytest.raises(ValueError, match=f"shared_order=True is not allowed with algo='{algo}'"):
        chain_trainer(algo, shared_order=True)


# ------------------------------------------------------------------------------ K-averaging, scale
def test_average_and_interpolation_of_policy_parameters_include_log_std():
    env = "toy/TwoVariable-v0"
    members = [agent_models(env, seed=s, policy_kwargs=dict(net_arch=[4])) for s in range(3)]
    expected = {a: {k: th.stack([m[a].policy.state_dict()[k] for m in members]).mean(0)
                    for k in members[0][a].policy.state_dict()} for a in members[0]}  # fmt: skip
    start = clone_models(members[0])
    start_params = {a: copy.deepcopy(m.policy.state_dict()) for a, m in start.items()}
    mean = average_policies(members)
    for agent, model in mean.items():
        assert "log_std" in expected[agent]
        for key, value in model.policy.state_dict().items():
            assert th.allclose(value, expected[agent][key]), key
    mu = interpolate_policies(start, mean, 0.25)
    for agent, model in mu.items():
        for key, value in model.policy.state_dict().items():
            target = start_params[agent][key] + 0.25 * (expected[agent][key] - start_params[agent][key])
            assert th.allclose(value, target, atol=1e-7), key
        assert model is not mean[agent]


@pytest.mark.parametrize("overrides", [dict(lookahead_ensemble=3), dict(lookahead_scale=0.25)])
def test_behaviour_is_the_ensemble_mean_scaled_toward_pi_k(monkeypatch, overrides):
    calls = record(monkeypatch)
    with chain_trainer("happo", **overrides) as trainer:
        trainer.learn(24)
    k, alpha = overrides.get("lookahead_ensemble", 1), overrides.get("lookahead_scale", 1.0)
    active = [it for it in iterations(calls) if len(it) > 1]
    assert active and all(len(it) == k + 1 for it in active)
    for it in active:
        *members, real = it
        for agent in real["start"]:
            start = real["start"][agent].state_dict()
            mu = copy.deepcopy(real["start"][agent])
            mean = {key: th.stack([m["new"][agent].state_dict()[key] for m in members]).mean(0) for key in start}
            mu.load_state_dict({key: start[key] + alpha * (mean[key] - start[key]) for key in start})
            expected = behaviour_log_prob(mu, real["batch"], agent)
            np.testing.assert_allclose(real_batch_log_prob(real["batch"], agent), expected, atol=1e-5)
        if k > 1:  # independent twin batches
            assert not np.array_equal(members[0]["batch"].agents["agent_0"].actions,
                                      members[1]["batch"].agents["agent_0"].actions)  # fmt: skip


def test_auto_scale_is_the_clipped_bias_corrected_ema_of_alpha_star():
    config = LookaheadConfig(forecast="last_step", lookahead_scale=AutoScale(ema=0.5))
    assert LookaheadConfig.from_dict({"forecast": "last_step", "lookahead_scale": "auto", "scale_ema": 0.5}) == config
    la = LastStep(config)
    assert la.scale == 1.0  # the paper's value until the first measurement
    la.observe_scale(0.2)
    assert la.scale == pytest.approx(0.2)  # bias-corrected: the first measurement itself
    la.observe_scale(3.0)  # clipped to 1
    assert la.scale == pytest.approx((0.5 * 0.5 * 0.2 + 0.5 * 1.0) / (1 - 0.25))
    la.observe_scale(math.nan)  # ignored
    assert la.scale_state["count"] == 2
    assert LookaheadConfig(lookahead_scale=0.3).lookahead_scale == 0.3
    assert LookaheadConfig(lookahead_scale=-1.0).lookahead_scale == -1.0  # the reflected control


def test_negative_scale_reflects_the_lookahead_step_through_pi_k():
    env = "toy/TwoVariable-v0"
    start, ahead = (agent_models(env, seed=s, policy_kwargs=dict(net_arch=[4])) for s in (0, 1))
    mu = interpolate_policies(start, ahead, -1.0)
    for agent, model in mu.items():
        begin, end = start[agent].policy.state_dict(), ahead[agent].policy.state_dict()
        for key, value in model.policy.state_dict().items():
            assert th.allclose(value, 2 * begin[key] - end[key], atol=1e-6), key


def test_auto_scale_is_used_for_the_next_behaviour_and_resumes(tmp_path, monkeypatch):
    with chain_trainer("happo", lookahead_scale="auto") as trainer:
        trainer.learn(16)
        used = trainer.forecast.scale
        assert trainer.forecast.scale_state["count"] >= 1 and 0.0 <= used <= 1.0
        path = trainer.save(tmp_path / "ckpt")
        trainer.learn(8)
        assert trainer.lookahead_logs["scale"] == pytest.approx(used)
        expected = state_of(trainer)
    with Trainer.load(path, verbose=0) as resumed:
        assert resumed.forecast.scale == pytest.approx(used)
        resumed.learn(8)
        assert_same_state(state_of(resumed), expected)


# ------------------------------------------------------------------------------ lookahead critic
def test_lookahead_critic_copy_is_fitted_on_twin_data_and_the_real_critic_untouched(monkeypatch):
    calls = record(monkeypatch)
    fits = []
    original = lookahead_module.fit_critic

    def fit(start, critic, batch, config, rng):
        before = copy.deepcopy(critic.state_dict())
        result = original(start, critic, batch, config, rng)
        real_now = trainer.critic.state_dict()
        untouched = all(th.equal(real_now[k], real_before[0][k]) for k in real_now)
        fits.append((critic, before, copy.deepcopy(critic.state_dict()), real_before[0], untouched))
        return result

    real_before = [None]
    monkeypatch.setattr(lookahead_module, "fit_critic", fit)
    with chain_trainer("happo", lookahead_critic="copy") as trainer:
        for _ in range(3):  # one iteration per learn call
            real_before[0] = copy.deepcopy(trainer.critic.state_dict())
            trainer.learn(8)
        real_critic = trainer.critic
    lookahead_calls = [c for c in calls if c["lookahead"]]
    assert len(fits) == len(lookahead_calls) >= 2
    for (copy_critic, before, after, real_state, untouched), call in zip(fits, lookahead_calls):
        assert untouched  # fitting the copy left the real critic as it was
        assert copy_critic is not real_critic and call["critic"] is copy_critic  # pi~ reads the copy
        assert any(not th.equal(before[k], after[k]) for k in before)  # the copy trained
        assert all(th.equal(before[k], real_state[k]) for k in before)  # starting from the real critic
    assert all(c["critic"] is real_critic for c in calls if not c["lookahead"])


@pytest.mark.parametrize("epochs", [None, 1])
def test_lookahead_critic_epochs_set_the_copys_fit_only(monkeypatch, epochs):
    fits = []
    original_fit = CentralCritic.fit

    def fit(self, *args, **kwargs):
        fits.append((self, self.config["n_epochs"]))
        return original_fit(self, *args, **kwargs)

    monkeypatch.setattr(CentralCritic, "fit", fit)
    with chain_trainer("happo", lookahead_critic="copy", lookahead_critic_epochs=epochs) as trainer:
        trainer.learn(24)
        real = trainer.critic
    real_epochs = {n for c, n in fits if c is real}
    copy_epochs = {n for c, n in fits if c is not real}
    assert real_epochs == {real.config["n_epochs"]} and copy_epochs  # the real critic keeps its own
    assert copy_epochs == {real.config["n_epochs"] if epochs is None else epochs}
    assert epochs is None or epochs != real.config["n_epochs"]  # the case tells the two apart


def test_lookahead_critic_copy_is_refused_for_ippo():
    with pytest.raises(ValueError, match="lookahead_critic='copy' is not allowed with algo='ippo'"):
        chain_trainer("ippo", lookahead_critic="copy")


# ------------------------------------------------------------------------------ hyperparameters, rollouts
def test_lookahead_hyperparameters_apply_to_the_lookahead_pass_only(monkeypatch):
    calls = record(monkeypatch)
    overrides = dict(lookahead_epochs=5, lookahead_learning_rate=1e-2, lookahead_clip_range=0.3)
    with chain_trainer("happo", lookahead_rollouts=3.0, **overrides) as trainer:
        trainer.learn(16)
        real_hyper = {
            a: (m.n_epochs, m.batch_size, m.lr_schedule(1.0), m.clip_range(1.0)) for a, m in trainer.models.items()
        }
    lookahead = [c for c in calls if c["lookahead"]]
    real = [c for c in calls if not c["lookahead"]]
    assert lookahead and real
    rollouts = math.ceil(3.0 * 8 / 2)  # 3 x (2 envs x 4 steps) over horizon 2
    for call in lookahead:
        assert call["batch"].n_envs == rollouts and call["batch"].size == 3 * 8
        assert all(h == (5, 3 * 8, 1e-2, 0.3) for h in call["hyper"].values())  # minibatches x 3 too
    for call in real:
        assert call["hyper"] == real_hyper and real_hyper["agent_0"][:2] == (2, 8)


# ------------------------------------------------------------------------------ twin refits
LEARNED_TINY = dict(
    model="learned", first_fit_epochs=2, fit_steps=2, fit_batch_size=8, fit_holdout=4,
    model_kwargs={"members": 2, "elites": 1, "hidden": [8]},
)  # fmt: skip


@pytest.mark.parametrize("every, expected", [(1, [1, 2, 3, 4, 5, 6, 7]), (3, [1, 3, 6])])
def test_fit_every_refits_the_twin_in_every_nth_iteration_and_resumes(monkeypatch, tmp_path, every, expected):
    twin_module = importlib.import_module("marl_lookahead.algos.twin")
    fits, original = [], twin_module.LearnedTwin.fit

    def fit(self):
        fits.append(current[0].iteration)
        return original(self)

    monkeypatch.setattr(twin_module.LearnedTwin, "fit", fit)
    current = [None]
    with chain_trainer("happo", fit_every=every, **LEARNED_TINY) as trainer:
        current[0] = trainer
        trainer.learn(8 * 4)  # iterations 0 (plain: empty buffer) .. 3
        path = trainer.save(tmp_path / "ckpt")
        trainer.learn(8 * 4)  # 4 .. 7
        refit = trainer.lookahead_logs["model_refit"]
        expected_state = state_of(trainer)
    assert fits == expected  # the first fit (iteration 1) always runs
    assert refit == (1.0 if 7 % every == 0 else 0.0)
    with Trainer.load(path, verbose=0) as resumed:
        current[0] = resumed
        resumed.learn(8 * 4)
        assert_same_state(state_of(resumed), expected_state)
    assert fits[len(expected) :] == [i for i in expected if i >= 4]


# ------------------------------------------------------------------------------ twin-free control
def extrapolated(previous, current):
    """An SB3 policy at current + (current - previous) (copies of SB3 policies)."""
    policy = copy.deepcopy(current)
    begin, end = previous.state_dict(), current.state_dict()
    policy.load_state_dict({k: 2 * end[k] - begin[k] if end[k].is_floating_point() else end[k] for k in end})
    return policy


@pytest.mark.parametrize("algo", ["happo", "mappo"])
def test_last_step_forecast_acts_with_pi_k_plus_the_last_real_step_and_builds_no_twin(monkeypatch, algo):
    calls = record(monkeypatch)
    with chain_trainer(algo, forecast="last_step", model="learned") as trainer:
        assert isinstance(trainer.forecast, LastStep) and not hasattr(trainer.forecast, "twin")
        trainer.learn(8 * 5)  # iterations 0-4
        actives = trainer.lookahead_logs["active"]
    assert all(not call["lookahead"] for call in calls) and len(calls) == 5  # no psi pass on model data
    assert actives == 1.0
    for k, call in enumerate(calls):
        for agent in call["start"]:
            if k < 2:  # the step pi^k - pi^{k-1} needs two real updates behind: plain
                mu = call["start"][agent]
            else:
                mu = extrapolated(calls[k - 1]["start"][agent], call["start"][agent])
                assert not np.allclose(  # a real step, not pi^k itself
                    behaviour_log_prob(mu, call["batch"], agent),
                    behaviour_log_prob(call["start"][agent], call["batch"], agent),
                )  # fmt: skip
            np.testing.assert_allclose(
                real_batch_log_prob(call["batch"], agent), behaviour_log_prob(mu, call["batch"], agent), atol=1e-5
            )  # fmt: skip


def test_last_step_forecast_takes_the_scale_and_resumes_bit_for_bit(tmp_path, monkeypatch):
    calls = record(monkeypatch)
    with chain_trainer("happo", forecast="last_step", model="learned", lookahead_scale=-1.0) as trainer:
        trainer.learn(8 * 3)
        path = trainer.save(tmp_path / "ckpt")
        trainer.learn(8 * 2)
        expected = state_of(trainer)
    last = calls[-1]  # alpha = -1: mu = pi^k - (pi^k - pi^{k-1}) = pi^{k-1}, the previous policy
    for agent in last["start"]:
        np.testing.assert_allclose(
            real_batch_log_prob(last["batch"], agent),
            behaviour_log_prob(calls[-2]["start"][agent], last["batch"], agent), atol=1e-5,
        )  # fmt: skip
    with Trainer.load(path, verbose=0) as resumed:
        assert resumed.forecast.has_data()
        resumed.learn(8 * 2)
        assert_same_state(state_of(resumed), expected)


# ------------------------------------------------------------------------------ diagnostics
def test_step_metric_alpha_star_and_cosine_on_hand_built_gaussian_steps():
    start = th.distributions.Normal(th.zeros(4, 1), 2 * th.ones(4, 1))
    real = th.distributions.Normal(th.full((4, 1), 0.4), 2 * math.exp(0.1) * th.ones(4, 1))  # mean +0.2 std
    ahead = th.distributions.Normal(th.full((4, 1), 0.8), 2 * math.exp(-0.1) * th.ones(4, 1))  # mean +0.4 std
    np.testing.assert_allclose(step_rows(start, real), [[0.2, math.sqrt(2) * 0.1]] * 4, rtol=1e-5)
    a, b = {"x": step_rows(start, real)}, {"x": step_rows(start, ahead)}
    # <a, b> = 0.2 * 0.4 + 2 * 0.1 * (-0.1) = 0.06; |b|^2 = 0.16 + 0.02 = 0.18; |a|^2 = 0.04 + 0.02
    assert inner(a, b) == pytest.approx(0.06, rel=1e-5)
    assert best_scale(a, b) == pytest.approx(1 / 3, rel=1e-5)
    assert cosine(a, b) == pytest.approx(0.06 / math.sqrt(0.06 * 0.18), rel=1e-5)
    assert math.isnan(best_scale(a, {"x": th.zeros(4, 2)}))


def test_step_metric_on_categoricals_is_the_fisher_metric_and_pools_agents():
    p = th.distributions.Categorical(probs=th.tensor([[0.5, 0.5, 0.0]]))  # a masked action
    q = th.distributions.Categorical(probs=th.tensor([[0.6, 0.4, 0.0]]))
    rows = step_rows(p, q)
    np.testing.assert_allclose(rows, [[0.1 / math.sqrt(0.5), -0.1 / math.sqrt(0.5), 0.0]], rtol=1e-5)
    kl = float(th.distributions.kl_divergence(p, q))
    assert inner({"a": rows}, {"a": rows}) == pytest.approx(2 * kl, rel=0.05)  # second order of 2 KL
    two = steps({"a": p, "b": p}, {"a": q, "b": q})
    assert inner(two, two) == pytest.approx(2 * inner({"a": rows}, {"a": rows}))


def test_noise_floor_of_two_identical_halves_is_perfect_alignment():
    with chain_trainer("happo", lookahead_steps=0, diagnostic_every=1) as trainer:
        trainer.learn(8)
        batch, _, _ = trainer.collector.collect(trainer.models, trainer.n_steps)

        def same(x):
            return np.concatenate([x[:, :1], x[:, :1]], axis=1)

        twins = RolloutBatch(
            {
                a: type(p)(same(p.obs), same(p.next_obs), same(p.actions), same(p.log_prob))
                for a, p in batch.agents.items()
            },
            same(batch.state), same(batch.next_state), same(batch.reward), same(batch.terminated),
            same(batch.truncated), same(batch.valid),
        )  # fmt: skip
        first, second = split_by_env(twins)
        np.testing.assert_array_equal(first.agents["agent_0"].actions, second.agents["agent_0"].actions)
        for model in trainer.models.values():  # one full-batch minibatch: both halves take the same step
            model.batch_size = twins.size
        order = ["agent_0", "agent_1"]
        config = trainer.on_policy_config
        halves = floor_policies(trainer.models, trainer.critic, twins, config, order, np.random.default_rng(0))
        start = diagnostics_module.action_distributions(trainer.models, twins)
        logs = floor_logs(start, halves, twins)
    assert logs["step_cosine_floor"] == pytest.approx(1.0, abs=1e-4)
    new = diagnostics_module.action_distributions(halves[0], twins)
    to_start = np.mean([diagnostics_module.mean_kl(new[a], start[a]) for a in new])
    assert to_start > 0 and logs["kl_gain_floor"] == pytest.approx(to_start, rel=1e-3)


def test_shared_distributions_run_each_distinct_model_once():
    with toy_trainer("toy/TwoVariable-v0", "happo") as trainer:
        batch, _, _ = trainer.collector.collect(trainer.models, trainer.n_steps)
        models = trainer.models
        clones = clone_models(models)
        mixed = {"agent_0": models["agent_0"], "agent_1": clones["agent_1"]}
        own, both, other = diagnostics_module.shared_distributions(batch, models, mixed, clones)
        assert both["agent_0"] is own["agent_0"] and both["agent_1"] is other["agent_1"]
        for models_set, shared in ((models, own), (mixed, both), (clones, other)):
            alone = diagnostics_module.action_distributions(models_set, batch)
            for agent in alone:
                assert diagnostics_module.mean_kl(alone[agent], shared[agent]) == 0.0


def test_kl_gain_lookahead_is_pi_tildes_own_gain_over_every_agent():
    start = {a: th.distributions.Normal(th.zeros(3, 1), th.ones(3, 1)) for a in ("a", "b")}
    new = {a: th.distributions.Normal(th.full((3, 1), 0.5), th.ones(3, 1)) for a in ("a", "b")}
    perfect = step_logs(start, new, new)  # pi~ = pi^{k+1}: the gain is all of KL(new || start) = 0.125
    assert perfect["kl_gain_lookahead"] == pytest.approx(0.125)
    assert step_logs(start, new, start)["kl_gain_lookahead"] == 0.0  # pi~ = pi^k predicts nothing


def test_kl_gain_lookahead_differs_from_kl_gain_where_the_first_agent_acts_with_pi_k():
    with chain_trainer("happo", shared_order=True, first_agent="start") as trainer:
        trainer.learn(32)
        logs = trainer.lookahead_logs
    per_agent = [logs[f"{a}/kl_gain"] for a in trainer.models]
    assert 0.0 in per_agent and logs["kl_gain"] == pytest.approx(np.mean(per_agent))
    assert np.isfinite(logs["kl_gain_lookahead"]) and logs["kl_gain_lookahead"] != logs["kl_gain"]
    with chain_trainer("happo") as trainer:  # mu = pi~ for every agent: the two are the same number
        trainer.learn(32)
        logs = trainer.lookahead_logs
    assert logs["kl_gain_lookahead"] == pytest.approx(logs["kl_gain"], rel=1e-5, abs=1e-9)


def test_plain_happo_with_diagnostics_logs_the_floor_and_trains_exactly_as_plain():
    env = "toy/TwoVariable-v0"
    runs = {}
    diagnosed = LookaheadConfig.for_env(env, lookahead_steps=0, diagnostic_every=3)
    for name, lookahead in (("plain", False), ("diagnosed", diagnosed)):
        with toy_trainer(env, "happo", lookahead=lookahead) as trainer:
            trainer.learn(4 * trainer.n_envs)
            runs[name] = state_of(trainer)
            logs = trainer.lookahead_logs
    assert_same_state(runs["diagnosed"], runs["plain"])
    assert np.isfinite(logs["kl_gain_floor"]) and -1 <= logs["step_cosine_floor"] <= 1  # iteration 3 of 0..3
    assert "kl_gain" not in logs  # no lookahead step to measure


def test_lookahead_logs_the_steps_scale_and_floor(tmp_path):
    with chain_trainer("happo", diagnostic_every=2) as trainer:
        trainer.learn(24)  # iterations 0 (plain: empty buffer), 1, 2 (floor)
        logs = trainer.lookahead_logs
    keys = ("step_cosine", "scale_star", "scale", "kl_gain", "kl_gain_lookahead", "kl_gain_floor", "step_cosine_floor")
    for key in keys:
        assert np.isfinite(logs[key]), key


def test_diagnostics_need_two_env_copies():
    models = agent_models("test/Chain-v0", seed=0, n_steps=4, batch_size=8, policy_kwargs=dict(net_arch=[8]))
    config = LookaheadConfig("oracle", lookahead_steps=0, probes=ProbeConfig(diagnostic_every=1))
    with pytest.raises(ValueError, match="diagnostic_every=1 is not allowed with n_envs=1"):
        Trainer("test/Chain-v0", models, "happo", n_envs=1, verbose=0, critic_kwargs=dict(net_arch=[8]),
                lookahead=config)  # fmt: skip


# ------------------------------------------------------------------------------ config
def test_bad_lever_settings_are_named():
    bad = {
        "lookahead_scale=0 is not allowed": dict(lookahead_scale=0),
        "lookahead_scale='best' is not allowed; use a finite nonzero number or 'auto'": dict(lookahead_scale="best"),
        "lookahead_scale=nan is not allowed": dict(lookahead_scale=math.nan),
        "lookahead_scale=True is not allowed": dict(lookahead_scale=True),
        "lookahead_critic_epochs=0 is not allowed": dict(lookahead_critic="copy", lookahead_critic_epochs=0),
        "lookahead_critic_epochs=1 is not allowed with lookahead_critic='real'": dict(lookahead_critic_epochs=1),
        "lookahead_ensemble=0 is not allowed": dict(lookahead_ensemble=0),
        "lookahead_rollouts=-1 is not allowed": dict(lookahead_rollouts=-1),
        "lookahead_epochs=1.5 is not allowed": dict(lookahead_epochs=1.5),
        "lookahead_learning_rate=0 is not allowed": dict(lookahead_learning_rate=0),
        "lookahead_clip_range=-0.1 is not allowed": dict(lookahead_clip_range=-0.1),
        "scale_ema=1 is not allowed": dict(scale_ema=1),
        "first_agent='start' is not allowed with shared_order=False": dict(first_agent="start"),
        "first_agent='last' is not allowed": dict(first_agent="last", shared_order=True),
        "shared_order=1 is not allowed": dict(shared_order=1),
        "lookahead_critic='model' is not allowed": dict(lookahead_critic="model"),
        "diagnostic_every=-1 is not allowed": dict(diagnostic_every=-1),
        "fit_every=0 is not allowed": dict(fit_every=0),
        "forecast='model' is not allowed; use one of ('learned', 'oracle', 'last_step', 'random_direction')": dict(
            forecast="model"
        ),
        "scale_ema=0.5 is not allowed with lookahead_scale=1.0: only 'auto' uses it": dict(scale_ema=0.5),
        "model='oracle' is not allowed with forecast='learned'": dict(forecast="learned", model="oracle"),
        "lookahead key 'lookahead_scales' is not allowed": dict(lookahead_scales=1.0),
        "lookahead twin keys ['lookahead_epochs'] are not allowed": dict(twin={"lookahead_epochs": 1}),
        "lookahead_steps=2 is not allowed with forecast='last_step'": dict(forecast="last_step", lookahead_steps=2),
        "lookahead_epochs=5 is not allowed with forecast='last_step': it sets pi~'s psi pass on twin data, which "
        "last_step does not run; set lookahead_epochs=None": dict(forecast="last_step", lookahead_epochs=5),
        "model='oracle' is not allowed with forecast='last_step'": dict(forecast="last_step", model="oracle"),
        "lookahead_ensemble=2 is not allowed with forecast='last_step'": dict(
            forecast="last_step", lookahead_ensemble=2
        ),
    }
    for message, overrides in bad.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            LookaheadConfig.from_dict(overrides)
    with pytest.raises(ValueError, match=re.escape("lookahead_scale='auto' is not allowed; use a finite nonzero")):
        LookaheadConfig(lookahead_scale="auto")  # typed: AutoScale(); the string only in mappings
    with pytest.raises(TypeError, match="twin=3 is not allowed; use a TwinConfig or a mapping of its fields"):
        LookaheadConfig.from_dict({"twin": 3})


def test_the_config_without_levers_is_the_papers_setting_whatever_the_defaults():
    env = "mamujoco/HalfCheetah-2x3-v0"
    paper = LookaheadConfig.without_levers(env)
    # the twin sizes of the default regime (grl2), its lookahead epochs back to the real update's
    assert paper == LookaheadConfig.for_env(env, lookahead_epochs=None)
    assert (paper.twin.model_rollouts, paper.twin.model_horizon, paper.twin.fit_steps) == (100, 10, 20)  # its pass
    assert paper.experimental == ExperimentalLevers() and paper.lookahead_scale == 1.0
    harl = LookaheadConfig.without_levers(env, regime="harl")
    assert harl == LookaheadConfig.for_env(env, regime="harl") == LookaheadConfig()
    assert LookaheadConfig.without_levers("toy/TwoVariable-v0").warmup_steps == 1  # the env's preset
    assert LookaheadConfig.without_levers(model="oracle").forecast == "oracle"
    assert LookaheadConfig.without_levers(forecast="last_step", lookahead_scale=-1.0).forecast == "last_step"


def test_grl2_regime_applies_to_plain_and_lookahead_presets():
    for algo in ("happo", "mappo"):
        cfg = presets("mamujoco/HalfCheetah-2x3-v0", algo, regime="grl2")
        assert (cfg["ppo"]["n_epochs"], cfg["ppo"]["batch_size"], cfg["ppo"]["clip_range"]) == (5, 100, 0.2)
        iteration = cfg["trainer"]["n_envs"] * cfg["ppo"]["n_steps"]
        assert iteration // cfg["ppo"]["batch_size"] == 40
        critic = cfg["trainer"]["critic_kwargs"]
        assert (critic["n_epochs"], critic["batch_size"], critic["clip_range_vf"]) == (5, 100, 0.2)
        # HalfCheetah 2x3 refines grl2's twin pass (400 x 10 rollouts, 5 epochs) to a cheaper one
        assert cfg["lookahead"] == {"model_rollouts": 100, "model_horizon": 10, "lookahead_epochs": 1, "fit_steps": 20}
        LookaheadConfig.from_dict(cfg["lookahead"])
        grl2 = {"model_rollouts": 400, "model_horizon": 10, "lookahead_epochs": 5}
        assert presets("mamujoco/HalfCheetah-3x2-v0", algo, regime="grl2")["lookahead"] == grl2
        ant = presets("mamujoco/Ant-4x2-v0", algo, regime="grl2")  # on any MA-MuJoCo task, over its values
        assert (ant["ppo"]["batch_size"], ant["ppo"]["clip_range"], ant["ppo"]["ent_coef"]) == (100, 0.2, 0.0)
    message = "regime='fast' is not allowed for 'mamujoco/Ant-4x2-v0'; use None (its default, 'grl2') or one of"
    with pytest.raises(ValueError, match=re.escape(f"{message} ['grl2', 'harl']")):
        presets("mamujoco/Ant-4x2-v0", regime="fast")
    with pytest.raises(ValueError, match="regime='grl2' is not allowed for 'toy/TwoVariable-v0'; it has no regimes"):
        presets("toy/TwoVariable-v0", regime="grl2")


@pytest.mark.parametrize("algo", ["ippo", "mappo", "happo"])
def test_halfcheetah_2x3_defaults_to_grl2_and_keeps_harl_one_argument_away(algo):
    env = "mamujoco/HalfCheetah-2x3-v0"
    assert default_regime(env) == "grl2" and preset_regimes(env) == ["grl2", "harl"]
    default, harl = presets(env, algo), presets(env, algo, regime="harl")
    assert default == presets(env, algo, regime="grl2")
    assert default["trainer"]["normalize_observations"] and default["trainer"]["normalize_reward"]
    assert "normalize_observations" not in harl["trainer"]  # harl stays HARL's values
    assert (default["ppo"]["n_epochs"], default["ppo"]["batch_size"], default["ppo"]["clip_range"]) == (5, 100, 0.2)
    critic = default["trainer"]["critic_kwargs"]
    assert (critic["n_epochs"], critic["batch_size"], critic["clip_range_vf"]) == (5, 100, 0.2)
    assert (harl["ppo"]["n_epochs"], harl["ppo"]["batch_size"], harl["ppo"]["clip_range"]) == (15, 4000, 0.05)
    critic = harl["trainer"]["critic_kwargs"]
    assert (critic["n_epochs"], critic["batch_size"], critic["clip_range_vf"]) == (15, 4000, 0.05)
    assert harl["lookahead"] == {} and default["trainer"]["algo"] == harl["trainer"]["algo"] == algo
    for field in ("learning_rate", "n_steps", "ent_coef", "gamma", "policy_kwargs"):
        assert default["ppo"][field] == harl["ppo"][field]  # grl2 changes the minibatches, epochs and clips only


def test_lookahead_true_takes_the_default_regimes_lookahead_part():
    env = "mamujoco/HalfCheetah-2x3-v0"
    cheetah = LookaheadConfig.for_env(env)  # HalfCheetah 2x3: grl2's twin with a cheaper pass
    twin, epochs = cheetah.twin, cheetah.experimental.lookahead_epochs
    assert (twin.model_rollouts, twin.model_horizon, twin.fit_steps, epochs) == (100, 10, 20, 1)
    assert cheetah == LookaheadConfig.for_env(env, regime="grl2")
    assert cheetah == LookaheadConfig.from_dict(presets(env)["lookahead"])
    grl2 = LookaheadConfig.for_env(env, model_rollouts=400, lookahead_epochs=5, fit_steps=40)  # grl2's own pass
    assert LookaheadConfig.for_env(env, regime="harl") == LookaheadConfig()
    assert LookaheadConfig.for_env(env, regime="harl", model_horizon=5).twin.model_horizon == 5
    # a whole group replaces the preset's entries of it; a flat key beside it wins within one mapping
    assert LookaheadConfig.for_env(env, twin=TwinConfig()).twin == TwinConfig()
    assert LookaheadConfig.for_env(env, twin={"model_horizon": 4}, model_horizon=6).twin.model_horizon == 6
    assert LookaheadConfig.for_env("mamujoco/Ant-4x2-v0") == grl2  # the other screened tasks: grl2's twin
    # ... except where the suite measured the twin-free variant best: collect with pi^{k-1}, no twin pass
    ant = LookaheadConfig.for_env("mamujoco/Ant-2x4-v0")
    assert ant == LookaheadConfig.for_env(
        env, forecast="last_step", lookahead_scale=-1.0, lookahead_epochs=None, model_rollouts=400, fit_steps=40
    )
    assert LookaheadConfig.for_env("mamujoco/Walker2d-2x3-v0") == ant  # the better of two below HAPPO there
    assert LookaheadConfig.for_env("mamujoco/Ant-2x4-v0", regime="harl") == LookaheadConfig()
    assert LookaheadConfig.for_env("mamujoco/HalfCheetah-6x1-v0") == LookaheadConfig()  # unscreened: harl
    assert LookaheadConfig.for_env("mamujoco/Swimmer-2x1-v0") == LookaheadConfig()  # no preset
    with pytest.raises(ValueError, match="regime='fast' is not allowed"):
        LookaheadConfig.for_env(env, regime="fast")
    models = agent_models(env, seed=0, n_steps=5, batch_size=10, n_epochs=1, policy_kwargs=dict(net_arch=[8]))
    with Trainer(env, models, "happo", n_envs=2, seed=0, verbose=0, lookahead=True,
                 critic_kwargs=dict(net_arch=[8], batch_size=10)) as trainer:  # fmt: skip
        assert trainer.lookahead_config == cheetah
