"""The Trainer end to end: learning the toy games, heterogeneous spaces, checkpoints, logging, bad input."""

import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

from marl_lookahead.algos import NonFiniteError, Trainer, agent_models
from marl_lookahead.checkpoint import CheckpointError, write_checkpoint
from marl_lookahead.envs import list_envs
from stubs import assert_same_state, hetero_trainer, resume_state, state_of, toy_trainer

TOY = ("toy/TwoVariable-v0", "toy/CookPurchaser-v0")
TARGET = {"toy/TwoVariable-v0": 3.8, "toy/CookPurchaser-v0": 1.0}


@pytest.mark.parametrize("algo", ["ippo", "mappo", "happo"])
@pytest.mark.parametrize("env", TOY)
def test_learns_the_toy_games(env, algo):
    with toy_trainer(env, algo) as trainer:
        for _ in range(20):
            trainer.learn(5 * trainer.n_envs)
            result = trainer.evaluate(n_episodes=4)
            if result["mean_return"] >= TARGET[env] - 1e-9:
                break
        assert result["mean_return"] >= TARGET[env] - 1e-9, (env, algo, trainer.num_timesteps, result)
        assert set(result) >= {"mean_return", "std_return", "returns", "mean_length", "lengths"}


@pytest.mark.parametrize("algo", ["ippo", "mappo", "happo"])
def test_resume_equals_uninterrupted_training(tmp_path, algo):
    env = "toy/TwoVariable-v0" if algo != "ippo" else "toy/CookPurchaser-v0"
    with toy_trainer(env, algo) as one_run:
        one_run.learn(6 * one_run.n_envs)
        expected = state_of(one_run)
    with toy_trainer(env, algo) as first:
        first.learn(3 * first.n_envs)
        first.save(tmp_path / "ckpt")
    with Trainer.load(tmp_path / "ckpt", verbose=0) as resumed:
        assert resumed.num_timesteps == 3 * resumed.n_envs
        resumed.learn(3 * resumed.n_envs)
        assert_same_state(state_of(resumed), expected)


@pytest.mark.parametrize("backend", ["sync", "async"])
def test_resume_mid_episode_equals_uninterrupted_training(tmp_path, backend):
    env = "test/HeteroSnapshots-v0"  # 5-step episodes, 8 steps per copy per iteration: always mid-episode
    with hetero_trainer("happo", env=env, vec=backend) as one_run:
        one_run.learn(48)
        expected = resume_state(one_run)
    with hetero_trainer("happo", env=env, vec=backend) as first:
        first.learn(16)
        assert (first.collector.episode_length > 0).any()
        first.save(tmp_path / "ckpt")
    with Trainer.load(tmp_path / "ckpt", verbose=0) as resumed:
        resumed.learn(32)
        assert_same_state(resume_state(resumed), expected)


def test_resume_without_env_snapshots_warns_and_restarts_episodes(tmp_path):
    with hetero_trainer("mappo") as first:
        first.learn(16)
        first.save(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "env_states.json").read_text()) is None
    with pytest.warns(UserWarning, match="has no get_env_state.*episodes in progress at the checkpoint restart"):
        resumed = Trainer.load(tmp_path / "ckpt", verbose=0)
    with resumed:
        assert (resumed.collector.episode_length == 0).all()
        resumed.learn(16)


def _mamujoco_has_snapshots():
    from marl_lookahead.envs import make

    return "mamujoco/HalfCheetah-2x3-v0" in list_envs() and hasattr(
        make("mamujoco/HalfCheetah-2x3-v0"), "get_env_state"
    )


@pytest.mark.skipif(not _mamujoco_has_snapshots(), reason="MA-MuJoCo has no get_env_state() yet")
def test_mamujoco_resume_mid_episode_equals_uninterrupted_training(tmp_path):
    env, kwargs = "mamujoco/HalfCheetah-2x3-v0", dict(env_kwargs={"max_episode_steps": 7}, n_envs=2)

    def trainer():
        models = agent_models(env, seed=0, n_steps=5, batch_size=10, n_epochs=1, policy_kwargs=dict(net_arch=[8]))
        return Trainer(
            env, models, "happo", seed=0, verbose=0, critic_kwargs=dict(net_arch=[8], batch_size=10), **kwargs
        )

    with trainer() as one_run:
        one_run.learn(30)
        expected = resume_state(one_run)
    with trainer() as first:
        first.learn(20)
        first.save(tmp_path / "ckpt")
    with Trainer.load(tmp_path / "ckpt", verbose=0) as resumed:
        resumed.learn(10)
        assert_same_state(resume_state(resumed), expected)


@pytest.mark.parametrize("algo", ["ippo", "mappo", "happo"])
def test_heterogeneous_spaces_train_save_and_predict(tmp_path, algo):
    with hetero_trainer(algo) as trainer:
        assert trainer.models["agent_0"].observation_space.shape == (3,)
        trainer.learn(32)
        assert trainer.num_timesteps == 32 and trainer.iteration == 2
        path = trainer.save(tmp_path / algo)
        result = trainer.evaluate(n_episodes=3, seed=1)
    assert len(result["returns"]) == 3 and all(1 <= n <= 5 for n in result["lengths"])
    expected = {
        "agent_0.zip",
        "agent_1.zip",
        "agents.json",
        "rng.pt",
        "trainer.json",
        "collector.npz",
        "env_states.json",
        "manifest.json",
    } | ({"critic.pt"} if algo != "ippo" else set())
    assert set(os.listdir(path)) == expected
    a0, a1 = PPO.load(path / "agent_0.zip"), PPO.load(path / "agent_1.zip")
    assert a0.num_timesteps == 32
    assert a0.predict(np.zeros(3, np.float32))[0].shape == (2,)
    assert a1.predict(np.zeros(2, np.float32))[0] in (0, 1, 2)
    with Trainer.load(path, verbose=0) as resumed:
        resumed.learn(16)
        assert resumed.num_timesteps == 48


def test_saved_zip_loads_in_a_fresh_process_with_sb3_only(tmp_path):
    with hetero_trainer() as trainer:
        trainer.learn(16)
        path = trainer.save(tmp_path / "run")
    code = (
        "import sys, numpy as np\n"
        "from stable_baselines3 import PPO\n"
        f"m = PPO.load({str(path / 'agent_0.zip')!r})\n"
        "a, _ = m.predict(np.zeros(3, np.float32), deterministic=True)\n"
        "assert a.shape == (2,) and m.num_timesteps == 16, (a, m.num_timesteps)\n"
        "assert not any(k.startswith('marl_lookahead') for k in sys.modules), 'imported marl_lookahead'\n"
        "print('ok')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": ""},
    )
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr


def test_save_overwrites_atomically(tmp_path):
    with hetero_trainer("happo") as trainer:
        trainer.learn(16)
        trainer.save(tmp_path / "ckpt")
        trainer.learn(16)
        trainer.save(tmp_path / "ckpt")
    assert os.listdir(tmp_path) == ["ckpt"]  # no temp or old dirs left behind
    state = json.loads((tmp_path / "ckpt" / "trainer.json").read_text())
    assert state["num_timesteps"] == 32 and state["config"]["algo"] == "happo"


def test_load_reports_missing_files_and_incompatible_env(tmp_path):
    with hetero_trainer() as trainer:
        trainer.learn(16)
        path = trainer.save(tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="manifest.json is missing"):
        Trainer.load(tmp_path)
    state = json.loads((path / "trainer.json").read_text())
    state["config"]["env"] = "toy/CookPurchaser-v0"
    (path / "trainer.json").write_text(json.dumps(state))
    with pytest.raises(CheckpointError, match="partial or corrupt: trainer.json has"):
        Trainer.load(path)
    write_checkpoint(path, lambda tmp: shutil.copytree(path, tmp, dirs_exist_ok=True))  # a new manifest
    with pytest.raises(ValueError, match=r"does not fit env 'toy/CookPurchaser-v0'.*agent_0: model observation"):
        Trainer.load(path)
    (path / "critic.pt").unlink()
    with pytest.raises(CheckpointError, match="critic.pt is missing"):
        Trainer.load(path)
    with pytest.raises(ValueError, match=r"cannot override \['n_envs'\]"):
        Trainer.load(path, n_envs=4)


def test_non_finite_loss_stops_with_a_checkpoint_of_the_last_good_state(tmp_path):
    with hetero_trainer(
        "happo",
        env_kwargs={"nan_after": 16},
        nan_checkpoint=str(tmp_path / "nan"),
        vec={"on_non_finite": "ignore"},  # the NaN reward reaches the loss
    ) as trainer:
        trainer.learn(32)  # 2 iterations of 8 steps per copy: still finite
        good = state_of(trainer)
        with pytest.raises(NonFiniteError, match=r"in iteration 3 .*agent_\d: the actor loss is nan") as info:
            trainer.learn(16)
    assert info.value.iteration == 3 and info.value.agent in ("agent_0", "agent_1")
    assert info.value.checkpoint == str(tmp_path / "nan")
    with Trainer.load(tmp_path / "nan", verbose=0) as restored:
        assert_same_state(state_of(restored), good)


def test_logs_the_documented_keys(tmp_path):
    formats = ["stdout", "csv"] + (["tensorboard"] if importlib.util.find_spec("tensorboard") else [])
    with hetero_trainer("happo", log_dir=str(tmp_path), log_formats=formats) as trainer:
        trainer.verbose = 1
        trainer.learn(32)
    with open(tmp_path / "progress.csv") as f:
        keys = set(next(csv.reader(f)))
    per_agent = {"approx_kl", "clip_fraction", "entropy", "policy_loss", "factor_mean", "factor_max"}
    expected = {
        "rollout/ep_rew_mean",
        "rollout/ep_len_mean",
        "time/fps",
        "train/critic_loss",
        "train/explained_variance",
    } | {f"train/{a}/{k}" for a in ("agent_0", "agent_1") for k in per_agent}
    assert expected <= keys
    if "tensorboard" in formats:
        assert any(name.startswith("events.out.tfevents") for name in os.listdir(tmp_path))


def test_callbacks_progress_bar_and_early_stop(capsys):
    class Count(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rollouts = 0

        def _on_rollout_end(self):
            self.rollouts += 1

        def _on_step(self):
            return True

    count = Count()
    with hetero_trainer() as trainer:
        trainer.learn(48, callback=count, progress_bar=True)
        assert count.rollouts == 3 and count.n_calls == 3 and count.num_timesteps == 48
        trainer.learn(48, callback=lambda local_vars, global_vars: False)  # stops after one iteration
        assert trainer.num_timesteps == 64
        with pytest.raises(TypeError, match="callback must be"):
            trainer.learn(16, callback=3)
    assert "steps/s" in capsys.readouterr().err


def test_evaluate_does_not_disturb_training_randomness():
    with hetero_trainer() as a:  # trainers share torch's global RNG: run them one after the other
        a.learn(16)
        first = a.evaluate(n_episodes=2, deterministic=False, seed=3)
        assert first == a.evaluate(n_episodes=2, deterministic=False, seed=3)
        a.learn(16)
        with_eval = state_of(a)
    with hetero_trainer() as b:
        b.learn(16)
        b.learn(16)
        assert_same_state(state_of(b), with_eval)


def test_async_backend_trains():
    with toy_trainer("toy/TwoVariable-v0", "mappo", vec="async", n_envs=4) as trainer:
        trainer.learn(8)
        assert trainer.num_timesteps == 8


@pytest.mark.skipif("mamujoco/HalfCheetah-6x1-v0" not in list_envs(), reason="MA-MuJoCo not registered yet")
def test_halfcheetah_6x1_heterogeneous_observations():
    env = "mamujoco/HalfCheetah-6x1-v0"
    models = agent_models(env, seed=0, n_steps=8, batch_size=8, n_epochs=1, policy_kwargs=dict(net_arch=[8]))
    assert [m.observation_space.shape[0] for m in models.values()] == [9, 9, 8, 9, 9, 8]
    with Trainer(env, models, "happo", seed=0, verbose=0, critic_kwargs=dict(net_arch=[8], batch_size=8)) as trainer:
        trainer.learn(16)
        assert trainer.num_timesteps == 16


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="unknown env id 'toy/Nope-v0'"):
        Trainer("toy/Nope-v0")
    models = agent_models("toy/TwoVariable-v0", n_steps=4, batch_size=4)
    with pytest.raises(ValueError, match=r"missing: \['agent_1'\]"):
        Trainer("toy/TwoVariable-v0", {"agent_0": models["agent_0"]})
    with pytest.raises(ValueError, match="algo='sac' is not allowed"):
        Trainer("toy/TwoVariable-v0", models, "sac")
    with pytest.raises(ValueError, match="n_envs=0"):
        Trainer("toy/TwoVariable-v0", models, n_envs=0)
    with pytest.raises(ValueError, match="pass log_dir"):
        Trainer("toy/TwoVariable-v0", models, log_formats=["csv"])
    with pytest.raises(ValueError, match="unknown entries"):
        Trainer("toy/TwoVariable-v0", models, log_formats=["xml"])
    with pytest.raises(TypeError, match="registered env id"):
        Trainer(object(), models)
    with Trainer("toy/TwoVariable-v0", models, verbose=0) as trainer:
        for bad in (0, -5, 2.5):
            with pytest.raises(ValueError, match=f"total_timesteps={bad}"):
                trainer.learn(bad)
        with pytest.raises(ValueError, match="n_episodes=0"):
            trainer.evaluate(0)
    sde = {
        **models,
        "agent_1": PPO("MlpPolicy", models["agent_1"].env, use_sde=True, n_steps=4, batch_size=4),
    }
    with pytest.raises(ValueError, match="agent_1: use_sde=True"):
        Trainer("toy/TwoVariable-v0", sde)
    models["agent_1"].gae_lambda = 0.5
    with pytest.raises(ValueError, match="gae_lambda differs between agents"):
        Trainer("toy/TwoVariable-v0", models)
