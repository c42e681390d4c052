"""The shipped policy (package data) loads with SB3 alone, walks, and stays small; export round-trips."""

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import PPO

import marl_lookahead as ml
from marl_lookahead import pretrained
from marl_lookahead.algos.rollout import evaluate_policies

if sys.version_info >= (3, 11):
    import tomllib
else:  # tomllib is new in 3.11; tomli (the test extra on 3.10) is the same parser
    import tomli as tomllib

ROOT = Path(pretrained.__file__).parent


def test_shipped_halfcheetah_policy_is_package_data_and_small():
    assert "halfcheetah-2x3-happo" in pretrained.names()
    info = pretrained.info("halfcheetah-2x3-happo")
    assert info["env"] == "mamujoco/HalfCheetah-2x3-v0" and info["algo"] == "happo" and info["steps"] == 1_000_000
    assert info["curve"]["points"][-1][0] == 1_000_000
    globs = tomllib.loads((ROOT.parent.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    shipped = {str(p.relative_to(ROOT.parent)) for p in (ROOT / "halfcheetah-2x3-happo").iterdir()}
    packaged = {str(p.relative_to(ROOT.parent)) for g in globs["marl_lookahead"] for p in ROOT.parent.glob(g)}
    assert shipped <= packaged  # every file of the folder goes into the wheel
    for agent in info["agents"]:
        assert 100_000 < os.path.getsize(ROOT / "halfcheetah-2x3-happo" / f"{agent}.zip") < 400_000


def test_shipped_policy_walks_and_loads_with_sb3_alone():
    models, info = pretrained.load("halfcheetah-2x3-happo")
    result = evaluate_policies(models, info["env"], n_episodes=1, deterministic=True, seed=0)
    assert result["mean_return"] > 6000 and result["lengths"] == [1000]
    plain = PPO.load(ROOT / "halfcheetah-2x3-happo" / "agent_0.zip", device="cpu")
    obs = np.zeros(ml.make(info["env"]).observation_space("agent_0").shape)
    np.testing.assert_array_equal(
        plain.predict(obs, deterministic=True)[0], models["agent_0"].predict(obs, deterministic=True)[0]
    )


def test_export_leaves_out_the_optimizer_state_only(tmp_path):
    models = ml.agent_models("toy/TwoVariable-v0", seed=0, n_steps=8, batch_size=8)
    with ml.Trainer("toy/TwoVariable-v0", models, seed=0, verbose=0, log_formats=()) as trainer:
        trainer.learn(16)
    trained_state = models["agent_0"].policy.optimizer.state_dict()["state"]
    assert trained_state  # Adam has moments after learning
    pretrained.export(models, tmp_path / "p", {"env": "toy/TwoVariable-v0"})
    models["agent_0"].save(tmp_path / "full.zip")
    assert os.path.getsize(tmp_path / "p" / "agent_0.zip") < os.path.getsize(tmp_path / "full.zip")
    assert models["agent_0"].policy.optimizer.state_dict()["state"].keys() == trained_state.keys()
    reloaded = PPO.load(tmp_path / "p" / "agent_0.zip", device="cpu")
    assert not reloaded.policy.optimizer.state_dict()["state"]
    obs = np.ones(1, dtype=np.float32)
    expected = models["agent_0"].predict(obs, deterministic=True)[0]
    assert reloaded.predict(obs, deterministic=True)[0] == pytest.approx(expected)
    assert (tmp_path / "p" / "info.yaml").read_text().endswith("agents:\n  agent_0: PPO\n  agent_1: PPO\n")
    with pytest.raises(ValueError, match=r"no shipped policy 'nothing'; shipped: \['halfcheetah-2x3-happo'"):
        pretrained.info("nothing")
