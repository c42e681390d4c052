"""`marl-lookahead train --config run.yaml`: every key a run config carries is honoured (one run with
each key away from its default, then one test per key)."""

import csv
import json

import pytest
import yaml

import marl_lookahead as ml
from marl_lookahead import runs
from marl_lookahead.cli import _train_config, build_parser, main

CONFIG = {
    "env": "toy/TwoVariable-v0",
    "algo": "mappo",
    "steps": 96,
    "seed": 7,
    "n_envs": 2,
    "checkpoint_every": 32,
    "keep_checkpoints": 2,
    "eval_every": 64,
    "eval_episodes": 3,
    "ppo": {"n_steps": 16, "batch_size": 16, "learning_rate": 0.00123},
}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run trained from the config file alone (no ENV_ID on the command line)."""
    folder = tmp_path_factory.mktemp("config-run")
    (folder / "run.yaml").write_text(yaml.safe_dump(CONFIG))
    assert main(["train", "--config", str(folder / "run.yaml"), "--out", str(folder / "runs"), "--no-progress"]) == 0
    return folder / "runs" / "seed-7"  # the config's seed names the run dir


@pytest.fixture(scope="module")
def final(run_dir):
    with ml.Trainer.load(run_dir / runs.FINAL, verbose=0, log_formats=()) as trainer:
        yield trainer


def evaluations(run_dir):
    with (run_dir / runs.EVALUATIONS).open() as handle:
        return list(csv.DictReader(handle))


def test_env(final):
    assert final.env_id == CONFIG["env"]


def test_algo(final):
    assert final.algo == CONFIG["algo"]


def test_steps(final):
    assert final.num_timesteps == CONFIG["steps"]


def test_seed(run_dir):
    assert yaml.safe_load((run_dir / runs.CONFIG).read_text())["seed"] == CONFIG["seed"]
    assert not (run_dir.parent / "seed-0").exists()


def test_n_envs(final):
    assert final.n_envs == CONFIG["n_envs"]


def test_checkpoint_every_and_keep_checkpoints(run_dir):
    # checkpoints at 32, 64 and 96 steps; the newest 2 are kept
    assert sorted(p.name for p in (run_dir / runs.CHECKPOINTS).iterdir()) == ["step-0000000064", "step-0000000096"]


def test_eval_every(run_dir):
    assert [int(row["steps"]) for row in evaluations(run_dir)] == [64, 96]


def test_eval_episodes(run_dir):
    assert all(len(json.loads(row["returns"])["returns"]) == 3 for row in evaluations(run_dir))


def test_ppo(final):
    for model in final.models.values():
        assert (model.n_steps, model.batch_size, model.learning_rate) == (16, 16, 0.00123)


def test_command_line_overrides_the_config(tmp_path):
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(CONFIG))
    args = ["train", "toy/CookPurchaser-v0", "--config", str(tmp_path / "run.yaml"), "--algo", "happo"]
    config = _train_config(build_parser().parse_args([*args, "--steps", "32", "--out", "x"]))
    assert (config["env"], config["algo"], config["steps"], config["seed"]) == ("toy/CookPurchaser-v0", "happo", 32, 7)


def test_a_config_without_env_needs_an_env_id(tmp_path, capsys):
    (tmp_path / "run.yaml").write_text("steps: 32\n")
    assert main(["train", "--config", str(tmp_path / "run.yaml"), "--out", str(tmp_path / "x")]) == 2
    assert "give an ENV_ID" in capsys.readouterr().err
