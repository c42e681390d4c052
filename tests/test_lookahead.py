"""Teammate lookahead: exactness when off, the V-trace of the real phase, isolation of the throw-away
copy, learning the toy games, checkpoints and diagnostics."""

import copy
import csv
import hashlib
import importlib
import os

import numpy as np
import pytest
import torch as th

from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models, gae, presets
from marl_lookahead.algos.forecast import NoForecast
from marl_lookahead.algos.lookahead_config import TwinConfig
from marl_lookahead.algos.update import OffPolicyConfig
from stubs import assert_same_state, chain_trainer, hetero_trainer, resume_state, state_of, toy_trainer

trainer_module = importlib.import_module("marl_lookahead.algos.trainer")
lookahead_module = importlib.import_module("marl_lookahead.algos.lookahead")
update_module = importlib.import_module("marl_lookahead.algos.update")
TARGET = {"toy/TwoVariable-v0": 3.8, "toy/CookPurchaser-v0": 1.0}


def record_updates(monkeypatch):
    """Wrap the trainer's psi: every call's batch, start / resulting policies (copies) and critic values."""
    calls = []
    original = trainer_module.update_in_place

    def wrapped(start, critic, batch, config, rng, train_critic=True, order=None):
        call = dict(batch=copy.deepcopy(batch), config=config, train_critic=train_critic, order=order)
        call["start"] = {a: copy.deepcopy(m.policy) for a, m in start.items()}
        call["values"] = (critic.predict(batch.state), critic.predict(batch.next_state))
        new, stats = original(start, critic, batch, config, rng, train_critic, order)
        call["new"] = {a: copy.deepcopy(m.policy) for a, m in new.items()}
        call["order"] = stats.order
        calls.append(call)
        return new, stats

    monkeypatch.setattr(trainer_module, "update_in_place", wrapped)  # the real pass
    monkeypatch.setattr(lookahead_module, "update_in_place", wrapped)  # the lookahead pass
    return calls


def record_advantages(monkeypatch):
    """The raw (pre-normalization) advantages every actor update receives."""
    seen = []
    original = update_module._train_actor

    def wrapped(agent, model, samples, *args):
        seen.append((agent, len(samples), samples.advantages.double().numpy().copy()))
        return original(agent, model, samples, *args)

    monkeypatch.setattr(update_module, "_train_actor", wrapped)
    return seen


def probability_table(policy, obs):
    """pi(a | o) for both actions of every row, from the policy's logits by a plain softmax."""
    with th.no_grad():
        logits = policy.action_net(policy.mlp_extractor.forward_actor(policy.extract_features(th.as_tensor(obs))))
    e = np.exp(logits.double().numpy() - logits.double().numpy().max(1, keepdims=True))
    return e / e.sum(1, keepdims=True)


def brute_force_vtrace(r, v, nv, term, done, rho, gamma, lam):
    """Targets v_s and action advantages from the definitions, one env column at a time."""
    t_max, n = r.shape
    targets, advantages = np.zeros_like(r), np.zeros_like(r)
    for j in range(n):
        for s in range(t_max):
            end = s
            while end < t_max - 1 and not done[end, j]:
                end += 1
            total = 0.0
            for t in range(s, end + 1):
                delta = r[t, j] + gamma * (1 - term[t, j]) * nv[t, j] - v[t, j]
                total += (
                    gamma ** (t - s)
                    * np.prod([lam * min(1.0, rho[i, j]) for i in range(s, t)])
                    * min(1.0, rho[t, j])
                    * delta
                )
            targets[s, j] = v[s, j] + total
    for j in range(n):
        for s in range(t_max):
            delta = r[s, j] + gamma * (1 - term[s, j]) * nv[s, j] - v[s, j]
            later = 0.0 if done[s, j] or s == t_max - 1 else targets[s + 1, j] - v[s + 1, j]
            advantages[s, j] = delta + gamma * lam * later
    return targets, advantages


@pytest.mark.parametrize("algo", ["mappo", "happo"])
def test_lookahead_off_or_in_warmup_is_bit_identical_to_plain(algo):
    env = "toy/TwoVariable-v0"
    runs = {}
    for name, lookahead in (
        ("plain", False),
        ("zero_steps", LookaheadConfig.for_env(env, lookahead_steps=0)),
        ("warmup", LookaheadConfig.for_env(env, warmup_steps=10_000)),
    ):
        with toy_trainer(env, algo, lookahead=lookahead) as trainer:
            trainer.learn(4 * trainer.n_envs)
            runs[name] = state_of(trainer)
            assert isinstance(trainer.forecast, NoForecast) == (name != "warmup")
    assert_same_state(runs["zero_steps"], runs["plain"])
    assert_same_state(runs["warmup"], runs["plain"])


def test_oracle_real_phase_vtrace_matches_brute_force_and_gae_on_policy(monkeypatch):
    calls, advantages = record_updates(monkeypatch), record_advantages(monkeypatch)
    with chain_trainer() as trainer:
        trainer.learn(16)  # iteration 1 plain (always), iteration 2 with the oracle lookahead
        gamma, lam = trainer.on_policy_config.gamma, trainer.on_policy_config.gae_lambda
    plain, model_phase, real = calls
    assert [c["train_critic"] for c in calls] == [True, False, True]
    assert model_phase["batch"].size == 16 and real["batch"].size == 8
    # the oracle's 8 trajectories start in the 2 real envs' current states (cycled), mid-episode
    np.testing.assert_array_equal(model_phase["batch"].state[0], real["batch"].state[0][np.arange(8) % 2])
    assert not np.array_equal(real["batch"].state[0][0], np.eye(3)[0])
    real_data = [adv for _, size, adv in advantages if size == 8]  # 2 agents of the plain, then the real call
    assert len(real_data) == 4

    batch = plain["batch"]  # rho = 1: the V-trace advantages are GAE's
    v, nv = plain["values"]
    _, expected = gae(batch.reward, v, nv, batch.terminated, batch.truncated, gamma, lam)
    for agent_advantages in real_data[:2]:
        np.testing.assert_allclose(agent_advantages, expected.ravel(), atol=1e-5)

    batch = real["batch"]  # sampled by mu = pi~ (the model-phase result); advantages of pi^k
    rho = np.ones(batch.reward.shape)
    for agent, part in batch.agents.items():
        obs, actions = part.obs.reshape(8, 3), part.actions.reshape(8)
        start = probability_table(real["start"][agent], obs)[np.arange(8), actions]
        mu = probability_table(model_phase["new"][agent], obs)[np.arange(8), actions]
        np.testing.assert_allclose(np.exp(part.log_prob.reshape(8)), mu, rtol=1e-5)  # stored log-probs are mu's
        rho *= (start / mu).reshape(rho.shape)
    assert np.abs(rho - 1).max() > 1e-3  # the lookahead really moved the behaviour away from pi^k
    v, nv = real["values"]
    done = batch.terminated | batch.truncated
    _, expected = brute_force_vtrace(batch.reward, v, nv, batch.terminated, done, rho, gamma, lam)
    for agent_advantages in real_data[2:]:
        np.testing.assert_allclose(agent_advantages, expected.ravel(), atol=1e-5)


def digest(trainer):
    parts = []
    for model in trainer.models.values():
        parts += [repr(model.policy.state_dict()), repr(model.policy.optimizer.state_dict())]
    parts += [repr(trainer.critic.state_dict()), repr(trainer.critic.optimizer.state_dict())]
    return hashlib.sha256("".join(parts).encode()).hexdigest()


@pytest.mark.parametrize("algo", ["mappo", "happo"])
def test_lookahead_copy_never_changes_real_actors_critic_or_optimizers(monkeypatch, algo):
    original = trainer_module.update_in_place
    checks = []
    with toy_trainer("toy/TwoVariable-v0", algo, lookahead=True) as trainer:

        def wrapped(start, critic, batch, config, rng, train_critic=True, order=None):
            before = digest(trainer)
            result = original(start, critic, batch, config, rng, train_critic, order)
            if not train_critic:  # the model phase: its start policies are copies
                assert all(start[a] is not trainer.models[a] for a in start)
                checks.append(before == digest(trainer))
            return result

        monkeypatch.setattr(trainer_module, "update_in_place", wrapped)
        monkeypatch.setattr(lookahead_module, "update_in_place", wrapped)
        trainer.learn(3 * trainer.n_envs)
    assert checks == [True, True]


@pytest.mark.parametrize("algo", ["mappo", "happo"])
@pytest.mark.parametrize("env", sorted(TARGET))
def test_lookahead_learns_the_toy_games(env, algo):
    with toy_trainer(env, algo, lookahead=True) as trainer:
        for _ in range(20):
            trainer.learn(2 * trainer.n_envs)
            result = trainer.evaluate(n_episodes=4)
            if result["mean_return"] >= TARGET[env] - 1e-9:
                break
        assert result["mean_return"] >= TARGET[env] - 1e-9, (env, algo, trainer.num_timesteps, result)
        assert trainer.lookahead_logs["active"] == 1.0 and np.isfinite(trainer.lookahead_logs["kl_gain"])


def test_lookahead_steps_repeat_the_model_phase_from_the_newest_lookahead(monkeypatch):
    calls = record_updates(monkeypatch)
    with chain_trainer(lookahead_steps=3) as trainer:
        trainer.learn(16)
    assert [c["train_critic"] for c in calls] == [True, False, False, False, True]
    for previous, following in zip(calls[1:3], calls[2:4]):  # round j + 1 starts from round j's result
        for agent, policy in following["start"].items():
            assert all(
                th.equal(p, q)
                for p, q in zip(policy.state_dict().values(), previous["new"][agent].state_dict().values())
            )


@pytest.mark.parametrize("model", ["learned", "oracle"])
def test_resume_with_lookahead_equals_uninterrupted_training(tmp_path, model):
    env = "toy/TwoVariable-v0"
    lookahead = LookaheadConfig.for_env(env, model=model)
    with toy_trainer(env, "happo", lookahead=lookahead) as one_run:
        one_run.learn(6 * one_run.n_envs)
        expected = state_of(one_run)
        expected_model = one_run.forecast.twin.state_dict()
    with toy_trainer(env, "happo", lookahead=lookahead) as first:
        first.learn(3 * first.n_envs)
        path = first.save(tmp_path / "ckpt")
    files = set(os.listdir(path))
    assert ({"buffer.npz", "dynamics.pt", "twin.pt"} <= files) == (model == "learned")
    with Trainer.load(path, verbose=0) as resumed:
        assert resumed.lookahead_config == lookahead
        if model == "learned":
            assert len(resumed.forecast.twin.buffer) == 3 * resumed.n_envs
        resumed.learn(3 * resumed.n_envs)
        assert_same_state(state_of(resumed), expected)
        if model == "learned":
            got = resumed.forecast.twin.state_dict()
            assert th.equal(got["generator"], expected_model["generator"])
            for key, value in expected_model["dynamics"]["net"].items():
                assert th.equal(got["dynamics"]["net"][key], value), key


def test_resume_mid_episode_with_a_learned_twin_with_projection_and_termination_nets(tmp_path):
    model_kwargs = dict(members=2, elites=1, hidden=[8], termination_hidden=[4], projection_hidden=[4])
    lookahead = LookaheadConfig(
        warmup_steps=16,
        twin=TwinConfig(model_rollouts=4, model_horizon=3, fit_steps=5, first_fit_epochs=5, model_kwargs=model_kwargs),
    )
    with hetero_trainer("happo", env="test/HeteroSnapshots-v0", lookahead=lookahead) as one_run:
        one_run.learn(64)
        expected = resume_state(one_run)
        assert (
            one_run.forecast.twin.dynamics.projection is not None and one_run.forecast.twin.dynamics.learns_termination
        )
    with hetero_trainer("happo", env="test/HeteroSnapshots-v0", lookahead=lookahead) as first:
        first.learn(32)
        path = first.save(tmp_path / "ckpt")
    with Trainer.load(path, verbose=0) as resumed:
        resumed.learn(32)
        assert_same_state(resume_state(resumed), expected)


def test_buffer_stores_the_clipped_actions_the_env_received():
    with toy_trainer("toy/TwoVariable-v0", "mappo", lookahead=True) as trainer:
        trainer.learn(trainer.n_envs)
        stored = trainer.forecast.twin.buffer.all().actions["agent_0"]
    assert stored.min() >= 0.0 and stored.max() <= 1.0 and len(np.unique(stored)) > 2
    assert ((stored == 0.0) | (stored == 1.0)).any()  # std 1 around 0.1: many samples were clipped


def test_lookahead_logs_its_diagnostics(tmp_path):
    with toy_trainer(
        "toy/TwoVariable-v0", "happo", lookahead=True, log_dir=str(tmp_path), log_formats=["csv"]
    ) as trainer:
        trainer.learn(3 * trainer.n_envs)
    with open(tmp_path / "progress.csv") as f:
        keys = set(next(csv.reader(f)))
    per_agent = ("kl_gain", "kl_new_start", "kl_new_lookahead", "lookahead_kl", "weight_mean", "weight_max")
    expected = {f"lookahead/{a}/{k}" for a in ("agent_0", "agent_1") for k in per_agent} | {
        f"lookahead/{k}"
        for k in (
            "active", "kl_gain", "rho_mean", "rho_max", "rho_truncated_fraction", "model_holdout_nll",
            "model_holdout_mse", "model_disagreement", "cut_by_disagreement_fraction", "non_finite_fraction",
            "time_model_fit", "time_model_rollout", "time_lookahead_update", "time_real_rollout", "time_real_update",
        )
    }  # fmt: skip
    assert expected <= keys, expected - keys


def _mamujoco_has_snapshots():
    from marl_lookahead.envs import list_envs, make

    env = "mamujoco/HalfCheetah-2x3-v0"
    return env in list_envs() and hasattr(make(env), "get_env_state")


@pytest.mark.skipif(not _mamujoco_has_snapshots(), reason="MA-MuJoCo has no get_env_state() yet")
def test_mamujoco_oracle_starts_in_the_real_physics_states(monkeypatch):
    calls = record_updates(monkeypatch)
    env = "mamujoco/HalfCheetah-2x3-v0"
    models = agent_models(env, seed=0, n_steps=5, batch_size=10, n_epochs=1, policy_kwargs=dict(net_arch=[8]))
    config = LookaheadConfig("oracle", warmup_steps=0, twin=TwinConfig(model_rollouts=4, model_horizon=3))
    with Trainer(env, models, "happo", n_envs=2, seed=0, verbose=0, lookahead=config,
                 critic_kwargs=dict(net_arch=[8], batch_size=10)) as trainer:  # fmt: skip
        trainer.learn(20)
    _, model_phase, real = calls
    np.testing.assert_array_equal(model_phase["batch"].state[0], real["batch"].state[0][np.arange(4) % 2])
    for agent, part in model_phase["batch"].agents.items():
        np.testing.assert_array_equal(part.obs[0], real["batch"].agents[agent].obs[0][np.arange(4) % 2])


def test_ippo_with_an_oracle_lookahead_trains():
    with toy_trainer(
        "toy/CookPurchaser-v0",
        "ippo",
        lookahead=LookaheadConfig.for_env("toy/CookPurchaser-v0", model="oracle"),
    ) as trainer:
        trainer.learn(2 * trainer.n_envs)
        assert trainer.lookahead_logs["active"] == 1.0


def test_oracle_without_env_snapshots_warns_and_starts_fresh_episodes():
    models = agent_models(
        "test/Hetero-v0", seed=0, n_steps=4, batch_size=8, n_epochs=1, policy_kwargs=dict(net_arch=[8])
    )
    config = LookaheadConfig("oracle", warmup_steps=0, twin=TwinConfig(model_rollouts=4, model_horizon=2))
    with Trainer(
        "test/Hetero-v0",
        models,
        n_envs=2,
        seed=0,
        verbose=0,
        lookahead=config,
        critic_kwargs=dict(net_arch=[8]),
    ) as trainer:
        with pytest.warns(UserWarning, match="no get_env_state.*fresh episodes"):
            trainer.learn(16)


def test_bad_lookahead_settings_are_named():
    with pytest.raises(ValueError, match="forecast='perfect' is not allowed"):
        LookaheadConfig.from_dict({"model": "perfect"})
    with pytest.raises(ValueError, match="lookahead_steps=-1 is not allowed"):
        LookaheadConfig(lookahead_steps=-1)
    with pytest.raises(ValueError, match="model_rollouts=0 is not allowed"):
        LookaheadConfig.from_dict({"model_rollouts": 0})
    with pytest.raises(ValueError, match="clip_around='mu' is not allowed"):
        LookaheadConfig.from_dict({"clip_around": "mu"})
    with pytest.raises(ValueError, match="factor_clip=0.5 is not allowed"):
        LookaheadConfig(real_update=OffPolicyConfig(factor_clip=0.5))
    with pytest.raises(ValueError, match="max_disagreement=0 is not allowed"):
        LookaheadConfig.from_dict({"twin": {"max_disagreement": 0}})
    with pytest.raises(TypeError, match="lookahead='yes' is not allowed"):
        toy_trainer("toy/TwoVariable-v0", "mappo", lookahead="yes")
    assert presets("toy/TwoVariable-v0")["lookahead"]["warmup_steps"] == 1
    assert LookaheadConfig.for_env("mamujoco/HalfCheetah-2x3-v0", regime="harl") == LookaheadConfig()
