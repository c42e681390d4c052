"""Observation normalization and reward scaling in the Trainer: the running statistics, where they are
applied and fitted, checkpoints, and SB3 zips that act on raw observations."""

import csv
import json
import os
import shutil

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.running_mean_std import RunningMeanStd as SB3RunningMeanStd

import marl_lookahead.algos.lookahead as lookahead_module
from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models
from marl_lookahead.algos.normalization import Normalizer, RunningMeanStd
from marl_lookahead.algos.rollout import env_actions, flatten, sample_actions
from marl_lookahead.algos.state import trainer_parts
from marl_lookahead.checkpoint import write_checkpoint
from stubs import assert_same_state, hetero_trainer, state_of, toy_trainer

NORM = dict(normalize_observations=True, normalize_reward=True)
SNAPSHOTS = "test/HeteroSnapshots-v0"  # resumes mid-episode


def normalizer_state(trainer):
    return {"normalizer": {k: th.as_tensor(np.asarray(v)) for k, v in trainer.normalizer.state_dict().items()}}


def test_running_statistics_merge_batches_like_one_batch_and_like_sb3():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (1, 7, 50)]
    ours, sb3 = RunningMeanStd((4,)), SB3RunningMeanStd(shape=(4,))
    for x in batches:
        ours.update(x)
        sb3.update(x)
    np.testing.assert_allclose(ours.mean, sb3.mean, rtol=1e-12)
    np.testing.assert_allclose(ours.var, sb3.var, rtol=1e-12)
    everything = np.concatenate(batches)
    np.testing.assert_allclose(ours.mean, everything.mean(0), rtol=1e-4)
    np.testing.assert_allclose(ours.var, everything.var(0), rtol=1e-3)


def test_policies_and_critic_see_normalized_inputs_fitted_on_real_steps_after_the_update():
    with hetero_trainer("happo", **NORM) as trainer:
        assert [p.name for p in trainer_parts(trainer)][:3] == ["policies", "critic", "normalizer"]
        trainer.learn(16)  # one iteration: its rollout saw the initial (identity) statistics
        before = {a: (rms.mean.copy(), rms.var.copy()) for a, rms in trainer.normalizer.obs_rms.items()}
        trainer.learn(16)
        batch = trainer.last_iteration.batch
        raw = batch.raw
        for agent, part in batch.agents.items():
            mean, var = before[agent]
            expected = np.clip((raw.agents[agent].obs - mean) / np.sqrt(var + 1e-8), -10, 10)
            np.testing.assert_allclose(part.obs, expected, rtol=1e-5, atol=1e-6)
        assert not np.array_equal(batch.state, raw.state)
        # fitted on the real steps after the update: pseudo-count + 2 iterations x 8 steps x 2 envs
        assert trainer.normalizer.state_rms.count == pytest.approx(1e-4 + 32)
        assert trainer.normalizer.return_rms.count == pytest.approx(1e-4 + 32)
        assert not np.allclose(trainer.normalizer.obs_rms["agent_0"].mean, before["agent_0"][0])


def test_reward_is_scaled_by_the_running_std_of_each_env_copys_discounted_return():
    with hetero_trainer("mappo", normalize_reward=True) as trainer:
        trainer.learn(16)
        first = trainer.last_iteration.batch.raw
        gamma = trainer.on_policy_config.gamma
        returns, expected = np.zeros(2), SB3RunningMeanStd(shape=())
        for t in range(first.n_steps):  # VecNormalize's norm_reward bookkeeping
            returns = returns * gamma + first.reward[t]
            expected.update(returns)
            returns[first.terminated[t] | first.truncated[t]] = 0.0
        assert trainer.normalizer.return_rms.var == pytest.approx(expected.var, rel=1e-9)
        np.testing.assert_allclose(trainer.normalizer.returns, returns)
        trainer.learn(16)
        batch = trainer.last_iteration.batch
        scale = np.sqrt(expected.var + 1e-8)
        np.testing.assert_allclose(batch.reward, np.clip(batch.raw.reward / scale, -10, 10))
        assert np.array_equal(batch.agents["agent_0"].obs, batch.raw.agents["agent_0"].obs)  # obs untouched


def test_resume_with_normalization_equals_uninterrupted_training(tmp_path):
    with hetero_trainer("happo", env=SNAPSHOTS, **NORM) as one_run:
        one_run.learn(48)
        expected, expected_stats = state_of(one_run), normalizer_state(one_run)
    with hetero_trainer("happo", env=SNAPSHOTS, **NORM) as first:
        first.learn(16)
        before = state_of(first)
        path = first.save(tmp_path / "ckpt")
        assert_same_state(state_of(first), before)  # export folds into copies: the live models are untouched
    assert {"normalizer.npz", "policies.pt"} <= set(os.listdir(path))
    with Trainer.load(path, verbose=0) as resumed:
        assert resumed.normalizer.observations and resumed.normalizer.reward
        resumed.learn(32)
        assert_same_state(state_of(resumed), expected)
        assert_same_state(normalizer_state(resumed), expected_stats)


def test_resume_with_normalization_and_a_learned_twin_equals_uninterrupted_training(tmp_path):
    env = "toy/TwoVariable-v0"
    kwargs = dict(lookahead=LookaheadConfig.for_env(env), **NORM)
    with toy_trainer(env, "happo", **kwargs) as one_run:
        one_run.learn(6 * one_run.n_envs)
        expected, expected_stats = state_of(one_run), normalizer_state(one_run)
    with toy_trainer(env, "happo", **kwargs) as first:
        first.learn(3 * first.n_envs)
        path = first.save(tmp_path / "ckpt")
    with Trainer.load(path, verbose=0) as resumed:
        resumed.learn(3 * resumed.n_envs)
        assert_same_state(state_of(resumed), expected)
        assert_same_state(normalizer_state(resumed), expected_stats)


def test_checkpoints_without_normalization_settings_still_load(tmp_path):
    with hetero_trainer("mappo") as first:
        first.learn(16)
        saved = first.save(tmp_path / "new")
        expected = state_of(first)
    config = json.loads((saved / "trainer.json").read_text())
    for key in ("normalize_observations", "normalize_reward", "clip_observations", "clip_reward"):
        del config["config"][key]  # as written before these options existed

    def write(folder):
        for name in os.listdir(saved):
            if name != "manifest.json":
                shutil.copy(saved / name, folder / name)
        (folder / "trainer.json").write_text(json.dumps(config))

    old = write_checkpoint(tmp_path / "old", write)
    with Trainer.load(old, verbose=0) as resumed:
        assert resumed.normalizer is None
        assert_same_state(state_of(resumed), expected)
        resumed.learn(16)


def _deterministic_actions_match(trainer, path):
    raw = trainer.last_iteration.batch.raw
    for agent, model in trainer.models.items():
        obs = flatten(raw.agents[agent].obs)
        seen = trainer.normalizer.obs({agent: obs})[agent]
        unclipped = (np.abs(seen) < trainer.normalizer.clip_observations).all(axis=1)
        assert unclipped.mean() > 0.5, "the test needs observations inside the clip bound"
        obs, seen = obs[unclipped], seen[unclipped]
        expected, _ = sample_actions({agent: model}, {agent: seen}, deterministic=True)
        loaded = PPO.load(path / f"{agent}.zip", device="cpu")  # SB3 alone, raw observations
        got, _ = loaded.predict(obs, deterministic=True)
        np.testing.assert_allclose(got, env_actions({agent: model}, expected)[agent], rtol=1e-4, atol=1e-5)
        with th.no_grad():  # the Gaussian mean before SB3's clipping, and the value head
            mean = loaded.policy.get_distribution(th.as_tensor(obs)).get_actions(deterministic=True).numpy()
            value = loaded.policy.predict_values(th.as_tensor(obs)).numpy()
            expected_value = model.policy.predict_values(th.as_tensor(seen)).numpy()
        np.testing.assert_allclose(mean, expected[agent], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(value, expected_value, rtol=1e-4, atol=1e-5)
        assert not np.allclose(loaded.predict(seen, deterministic=True)[0], got)  # the fold is not a no-op


def test_saved_zips_act_on_raw_observations_with_sb3_alone_toy(tmp_path):
    with hetero_trainer("ippo", **NORM) as trainer:
        trainer.learn(48)
        _deterministic_actions_match(trainer, trainer.save(tmp_path / "ckpt"))


def test_saved_zips_act_on_raw_observations_with_sb3_alone_mamujoco(tmp_path):
    env = "mamujoco/Walker2d-2x3-v0"
    models = agent_models(env, seed=0, n_steps=32, batch_size=64, n_epochs=1, policy_kwargs=dict(net_arch=[16]))
    critic = dict(net_arch=[16], batch_size=64, n_epochs=1)
    with Trainer(env, models, "happo", n_envs=2, seed=0, verbose=0, critic_kwargs=critic, **NORM) as trainer:
        trainer.learn(128)
        _deterministic_actions_match(trainer, trainer.save(tmp_path / "ckpt"))


def test_the_twin_models_raw_transitions_and_its_rollouts_are_normalized(monkeypatch):
    env = "toy/TwoVariable-v0"
    seen, trainers = [], []
    original = lookahead_module.update_in_place

    def spy(models, critic, batch, *args, **kwargs):  # checked with the statistics in force at the time
        raw, normalizer = batch.raw, trainers[0].normalizer
        seen.append(raw is not None and np.array_equal(batch.state, normalizer.state(raw.state)))
        return original(models, critic, batch, *args, **kwargs)

    monkeypatch.setattr(lookahead_module, "update_in_place", spy)
    with toy_trainer(env, "happo", lookahead=LookaheadConfig.for_env(env), normalize_observations=True) as trainer:
        trainers.append(trainer)
        trainer.learn(4 * trainer.n_envs)
        assert seen and all(seen), seen  # the twin's rollouts, as the lookahead's update saw them
        normalizer = trainer.normalizer
        buffer = trainer.forecast.twin.buffer.all()
        real = trainer.last_iteration.batch.raw  # the newest real steps are the buffer's last rows
        np.testing.assert_array_equal(buffer.state[-real.size :], flatten(real.state))
        # fitted on the real steps only (4 iterations), never on the twin's rollouts
        assert normalizer.state_rms.count == pytest.approx(1e-4 + trainer.num_timesteps)


def test_the_fraction_of_clipped_entries_is_logged(tmp_path):
    kwargs = dict(normalize_observations=True, clip_observations=0.5, log_dir=str(tmp_path), log_formats=("csv",))
    with hetero_trainer("happo", **kwargs) as trainer:
        trainer.learn(32)
        batch = trainer.last_iteration.batch
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    obs = np.concatenate([np.abs(part.obs).reshape(-1) for part in batch.agents.values()])
    assert float(rows[-1]["rollout/obs_clip_fraction"]) == pytest.approx((obs >= 0.5).mean())
    assert float(rows[-1]["rollout/state_clip_fraction"]) == pytest.approx((np.abs(batch.state) >= 0.5).mean())
    assert 0 < float(rows[-1]["rollout/obs_clip_fraction"]) < 1


def test_evaluation_sees_normalized_observations():
    with hetero_trainer("happo", normalize_observations=True) as trainer:
        trainer.learn(48)
        with_norm = trainer.evaluate(2)
        trainer.normalizer.observations = False
        without = trainer.evaluate(2)
    assert with_norm["returns"] != without["returns"]


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(clip_observations=0.0), ValueError, "clip_observations=0.0 is not allowed"),
        (dict(normalize_reward=True, clip_reward=-1), ValueError, "clip_reward=-1 is not allowed"),
        (dict(normalize_observations="yes"), TypeError, "normalize_observations='yes' is not allowed"),
    ],
)
def test_bad_normalization_arguments_name_the_argument(kwargs, error, match):
    with pytest.raises(error, match=match):
        hetero_trainer("mappo", **kwargs)


def test_observation_normalization_needs_box_observations():
    with pytest.raises(ValueError, match="normalize_observations=True is not allowed with agent_0's observation"):
        Normalizer({"agent_0": spaces.Discrete(3)}, None, n_envs=1, gamma=0.99)
    Normalizer({"agent_0": spaces.Discrete(3)}, None, n_envs=1, gamma=0.99, observations=False, reward=True)
