"""pi~'s trust region (``lookahead_target_kl``) and the random-direction control
(``forecast="random_direction"``): the step's norm and direction, seeding, resume, validation."""

import importlib

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models
from marl_lookahead.algos.twin_free import RandomDirection, actor_keys
from stubs import Spaces, assert_same_state, chain_trainer, state_of

lookahead_module = importlib.import_module("marl_lookahead.algos.lookahead")


# ------------------------------------------------------------------------------ trust region of pi~
def count_lookahead_steps(monkeypatch):
    """Per lookahead psi call: the copies' ``target_kl`` and how many optimizer steps each agent took."""
    calls = []
    original = lookahead_module.update_in_place

    def wrapped(start, critic, batch, config, rng, train_critic=True, order=None):
        call = {"target_kl": {a: m.target_kl for a, m in start.items()}, "steps": dict.fromkeys(start, 0)}
        for agent, model in start.items():
            step = model.policy.optimizer.step

            def counted(*args, _agent=agent, _step=step, **kwargs):
                call["steps"][_agent] += 1
                return _step(*args, **kwargs)

            model.policy.optimizer.step = counted
        calls.append(call)
        return original(start, critic, batch, config, rng, train_critic, order)

    monkeypatch.setattr(lookahead_module, "update_in_place", wrapped)
    return calls


def test_lookahead_target_kl_stops_the_lookahead_epochs_early_and_leaves_the_real_update_alone(monkeypatch):
    calls = count_lookahead_steps(monkeypatch)
    with chain_trainer("happo") as trainer:  # 16 twin rows in minibatches of 8, 2 epochs: 4 steps
        trainer.learn(8 * 3)
    assert calls and all(set(c["steps"].values()) == {4} for c in calls)
    assert all(set(c["target_kl"].values()) == {None} for c in calls)
    calls.clear()
    with chain_trainer("happo", lookahead_target_kl=1e-12) as trainer:
        trainer.learn(8 * 3)
        assert all(m.target_kl is None for m in trainer.models.values())  # the real agents keep theirs
    # the first minibatch is at pi^k (KL 0) and steps; after it the KL exceeds 1.5e-12 and the epochs stop
    assert calls and all(set(c["steps"].values()) == {1} for c in calls)
    assert all(set(c["target_kl"].values()) == {1e-12} for c in calls)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(lookahead_target_kl=0.0), "lookahead_target_kl=0.0"),
        (dict(lookahead_target_kl=-0.1), "lookahead_target_kl=-0.1"),
        (
            dict(forecast="last_step", lookahead_target_kl=0.01),
            "lookahead_target_kl=0.01 is not allowed with forecast='last_step'",
        ),
        (dict(forecast="random_direction", lookahead_steps=2), "lookahead_steps=2 is not allowed with forecast="),
        (
            dict(forecast="random_direction", lookahead_epochs=5),
            "lookahead_epochs=5 is not allowed with forecast='random_direction': it sets pi~'s psi pass",
        ),
        (dict(forecast="random"), "forecast='random' is not allowed; use one of ('learned', 'oracle', 'last_step', 'r"),
    ],
)
def test_config_rejects_bad_trust_region_and_random_direction_settings(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        LookaheadConfig.from_dict(kwargs)


def test_the_config_without_levers_drops_the_trust_region():
    assert LookaheadConfig.without_levers(lookahead_target_kl=None).experimental.lookahead_target_kl is None
    cfg = LookaheadConfig.from_dict({"lookahead_target_kl": 0.02})
    assert cfg.experimental.lookahead_target_kl == 0.02
    assert LookaheadConfig.without_levers().experimental.lookahead_target_kl is None


# ------------------------------------------------------------------------------ random direction
def two_models():
    obs = {a: spaces.Box(-np.inf, np.inf, (3,), np.float32) for a in ("a", "b")}
    act = {"a": spaces.Box(-1, 1, (2,), np.float32), "b": spaces.Discrete(3)}
    return agent_models(Spaces(obs, act), seed=0, n_steps=2, policy_kwargs=dict(net_arch=[8]))


def flat(state, keys):
    return th.cat([state[k].double().reshape(-1) for k in keys])


def stepped(memory, models, scale):
    """Record ``models`` as pi^{k-1}, move every actor parameter by ``scale`` times a fixed pattern, record
    them as pi^k; returns ``{agent: last step}`` over the actor keys."""
    memory.observe(None, models)
    steps = {}
    with th.no_grad():
        for i, (agent, model) in enumerate(models.items()):
            for p in model.policy.parameters():
                p.add_(scale * (i + 1) * th.linspace(-1, 1, p.numel()).reshape(p.shape))
            keys = actor_keys(model)
            steps[agent] = flat(model.policy.state_dict(), keys) - flat(memory.last[agent], keys)
    memory.observe(None, models)
    return steps


def test_random_direction_has_the_last_steps_norm_per_agent_a_random_direction_and_leaves_the_value_branch():
    models = two_models()
    memory = RandomDirection(LookaheadConfig(forecast="random_direction"), seed=3)
    last = stepped(memory, models, 0.01)
    ahead = memory.extrapolate(models)
    for agent, model in models.items():
        keys = actor_keys(model)
        assert "log_std" in keys or agent == "b"
        assert not any(k.startswith(("value_net.", "mlp_extractor.value_net.")) for k in keys)
        start, moved = model.policy.state_dict(), ahead[agent].policy.state_dict()
        step = flat(moved, keys) - flat(start, keys)
        assert float(step.norm()) == pytest.approx(float(last[agent].norm()), rel=1e-4)
        assert abs(float(step @ last[agent]) / float(step.norm() * last[agent].norm())) < 0.5  # not the last step
        for key in start:  # the value branch (and anything not an actor parameter) is pi^k's
            if key not in keys:
                assert th.equal(moved[key], start[key]), key


def test_random_direction_is_deterministic_under_a_seed_and_fresh_each_iteration():
    def directions(seed):
        models = two_models()
        memory = RandomDirection(LookaheadConfig(forecast="random_direction"), seed)
        stepped(memory, models, 0.01)
        keys = actor_keys(models["a"])
        start = flat(models["a"].policy.state_dict(), keys)
        return [flat(memory.extrapolate(models)["a"].policy.state_dict(), keys) - start for _ in range(2)]

    first, again, other = directions(5), directions(5), directions(6)
    assert all(th.equal(x, y) for x, y in zip(first, again))
    assert not th.allclose(first[0], first[1]) and not th.allclose(first[0], other[0])


def test_random_direction_forecast_trains_builds_no_twin_and_resumes_bit_for_bit(tmp_path):
    with chain_trainer("happo", forecast="random_direction", model="learned") as trainer:
        assert isinstance(trainer.forecast, RandomDirection) and not hasattr(trainer.forecast, "twin")
        trainer.learn(8 * 3)
        assert trainer.lookahead_logs["active"] == 1.0
        path = trainer.save(tmp_path / "ckpt")
        trainer.learn(8 * 2)
        expected = state_of(trainer)
    with Trainer.load(path, verbose=0) as resumed:
        resumed.learn(8 * 2)
        assert_same_state(state_of(resumed), expected)
    with chain_trainer("happo", forecast="random_direction", model="learned") as again:
        again.learn(8 * 5)
        assert_same_state(state_of(again), expected)  # the same seed, the same directions
    with chain_trainer("happo", forecast="last_step", model="learned") as last_step:
        last_step.learn(8 * 5)
        other = state_of(last_step)["agent_0"]
    assert not all(th.equal(other[k], expected["agent_0"][k]) for k in other)  # a behaviour of its own
