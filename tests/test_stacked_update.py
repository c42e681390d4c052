"""MAPPO's stacked update: same-shaped agents trained as one stacked network equal the per-agent update
(parameters, Adam states and stats, to float tolerance), fall back to it where they cannot stack, and
stay ordinary SB3 models that save and resume exactly."""

import copy

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from marl_lookahead.algos import Trainer, UpdateConfig, agent_models, update_in_place
from marl_lookahead.algos import update as update_module
from marl_lookahead.algos.stacked_update import stackable_groups
from stubs import Spaces, assert_same_state, state_of
from test_update import N_ENVS, T, make_batch, make_critic

ENV = "mamujoco/HalfCheetah-2x3-v0"  # two agents with 12 observations and 3 actions each


def same_shaped_models(n_agents=3, **kwargs):
    obs = {f"agent_{i}": spaces.Box(-np.inf, np.inf, (4,), np.float32) for i in range(n_agents)}
    act = {agent: spaces.Box(-0.5, 0.5, (2,), np.float32) for agent in obs}
    settings = dict(n_steps=T, batch_size=T * N_ENVS // 4, n_epochs=3, learning_rate=3e-2, max_grad_norm=0.05,
                    ent_coef=0.01, policy_kwargs=dict(net_arch=[16, 16]))  # fmt: skip
    return agent_models(Spaces(obs, act), seed=0, **{**settings, **kwargs})


def counting_stacked_calls(monkeypatch):
    calls = []
    original = update_module.train_stacked_actors

    def counted(models, *args, **kwargs):
        calls.append(list(models))
        return original(models, *args, **kwargs)

    monkeypatch.setattr(update_module, "train_stacked_actors", counted)
    return calls


def optimizer_states(model):
    return [(state["step"], state["exp_avg"], state["exp_avg_sq"]) for state in model.policy.optimizer.state.values()]


@pytest.mark.parametrize("mean_bound_coef", [0.0, 10.0])
def test_stacked_mappo_update_equals_the_per_agent_one(monkeypatch, mean_bound_coef):
    calls = counting_stacked_calls(monkeypatch)
    stacked_models = same_shaped_models(learning_rate=lambda progress: 3e-2 * progress)
    for model in stacked_models.values():
        model._current_progress_remaining = 0.5  # halfway through training: the rate is 1.5e-2
    per_agent_models = copy.deepcopy(stacked_models)
    batch = make_batch(stacked_models, behaviour_noise=0.1)
    results = {}
    for name, models, stack in (("stacked", stacked_models, True), ("per_agent", per_agent_models, False)):
        config = UpdateConfig("mappo", mean_bound_coef=mean_bound_coef, stack_agents=stack)
        critic, rng = make_critic(), np.random.default_rng(0)
        for _ in range(2):  # the second update starts from Adam states copied back by the first
            results[name] = update_in_place(models, critic, batch, config, rng)[1]
    assert calls == [list(stacked_models)] * 2  # the stacked path ran, once per update, on all three agents
    for agent in stacked_models:
        ours, theirs = stacked_models[agent].policy, per_agent_models[agent].policy
        for (key, value), other in zip(ours.state_dict().items(), theirs.state_dict().values()):
            th.testing.assert_close(value, other, rtol=1e-5, atol=1e-6, msg=key)
        assert not th.equal(ours.log_std, same_shaped_models()[agent].policy.log_std)  # it trained
        assert ours.optimizer.param_groups[0]["lr"] == theirs.optimizer.param_groups[0]["lr"] == 1.5e-2
        for mine, reference in zip(optimizer_states(stacked_models[agent]), optimizer_states(per_agent_models[agent])):
            assert mine[0] == reference[0] == 2 * 3 * 4  # 2 updates x 3 epochs x 4 minibatches
            th.testing.assert_close(mine[1:], reference[1:], rtol=1e-4, atol=1e-7)
        for key, value in results["per_agent"].agents[agent].items():
            assert results["stacked"].agents[agent][key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
    for key, value in results["per_agent"].critic.items():  # shared row orders: the same critic fit
        assert results["stacked"].critic[key] == pytest.approx(value, rel=1e-5), key


@pytest.mark.parametrize(
    "change",
    [
        {"target_kl": 0.01},  # SB3's early stop is per agent
        {"n_epochs": 2},
        {"ent_coef": 0.0},
        {"policy_kwargs": dict(net_arch=[8, 16])},
    ],
)
def test_agents_that_differ_train_alone(monkeypatch, change):
    calls = counting_stacked_calls(monkeypatch)
    models = same_shaped_models()
    models["agent_2"] = same_shaped_models(**change)["agent_2"]
    assert stackable_groups(models) == [["agent_0", "agent_1"]]
    batch = make_batch(models)
    update_in_place(models, make_critic(), batch, UpdateConfig("mappo"), np.random.default_rng(0))
    assert calls == [["agent_0", "agent_1"]]


def test_happo_and_a_different_adam_step_count_are_not_stacked(monkeypatch):
    calls = counting_stacked_calls(monkeypatch)
    models = same_shaped_models()
    update_in_place(models, make_critic(), make_batch(models), UpdateConfig("happo"), np.random.default_rng(0))
    assert calls == []  # HAPPO's agents depend on each other
    one = {"agent_0": models["agent_0"]}
    update_in_place(one, make_critic(), make_batch(one), UpdateConfig("mappo"), np.random.default_rng(0))
    assert stackable_groups(models) == [["agent_1", "agent_2"]]  # agent_0's Adam has taken more steps


def test_resume_of_stacked_mappo_equals_uninterrupted_training(tmp_path, monkeypatch):
    calls = counting_stacked_calls(monkeypatch)

    def trainer():
        models = agent_models(ENV, seed=0, n_steps=16, batch_size=16, n_epochs=2, policy_kwargs=dict(net_arch=[16]))
        critic = dict(net_arch=[16], batch_size=16, n_epochs=2)
        return Trainer(ENV, models, "mappo", n_envs=2, seed=0, verbose=0, critic_kwargs=critic)

    with trainer() as one_run:
        one_run.learn(3 * 32)
        expected = state_of(one_run)
    with trainer() as first:
        first.learn(32)
        first.save(tmp_path / "ckpt")
    with Trainer.load(tmp_path / "ckpt", verbose=0) as resumed:
        resumed.learn(2 * 32)
        assert_same_state(state_of(resumed), expected)
    assert len(calls) == 6 and all(group == ["agent_0", "agent_1"] for group in calls)
