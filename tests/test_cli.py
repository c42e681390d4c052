"""The console script through subprocesses, with tiny budgets."""

import csv
import subprocess
import sys

import pytest

from marl_lookahead import optional

TINY = ["--set", "ppo.n_steps=16", "--set", "ppo.batch_size=16", "--no-progress"]


def cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "marl_lookahead", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def test_envs_table(tmp_path):
    result = cli("envs", "--namespace", "toy", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "toy/TwoVariable-v0" in result.stdout and "Discrete(3)" in result.stdout


@pytest.mark.parametrize(
    "error, shown",
    [
        (
            optional.MissingPackageError("somepackage", "fakeoptional", "`make somepackage`"),
            "not installed: fakeoptional: needs somepackage, which is not installed; "
            "install it with `make somepackage`",
        ),
        (
            optional.IncompatiblePackageError("somepackage", "fakeoptional", "2.0", ">=1,<2"),
            "unusable: fakeoptional: needs somepackage>=1,<2, but somepackage 2.0 is installed; install a supported "
            "version with `pip install 'somepackage>=1,<2'`",
        ),
    ],
)
def test_envs_table_names_a_missing_or_unusable_optional_dependency(capsys, error, shown):
    import argparse

    import marl_lookahead as ml
    from marl_lookahead.cli import cmd_envs

    def needs_a_package():
        raise error

    ml.register("fakeoptional/Needs-v0", needs_a_package, override=True)
    assert cmd_envs(argparse.Namespace(namespace="fakeoptional")) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith("fakeoptional/Needs-v0")
    assert last.endswith(shown)


def test_train_resume_eval_plot(tmp_path):
    result = cli(
        "train",
        "toy/TwoVariable-v0",
        "--algo",
        "happo",
        "--steps",
        "96",
        "--seeds",
        "0,1",
        "--set",
        "checkpoint_every=32",
        "--out",
        "runs/tv",
        *TINY,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    seed_dir = tmp_path / "runs/tv/seed-0"
    assert (seed_dir / "config.yaml").is_file() and (seed_dir / "final/agent_0.zip").is_file()
    assert sorted(p.name for p in (seed_dir / "checkpoints").iterdir()) == [
        "step-0000000032",
        "step-0000000064",
        "step-0000000096",
    ]
    assert list(seed_dir.glob("events.out.tfevents.*"))

    # resume from an intermediate checkpoint: rows past it are dropped, none are duplicated
    import shutil

    shutil.rmtree(seed_dir / "final")
    for late in sorted((seed_dir / "checkpoints").iterdir())[1:]:
        shutil.rmtree(late)
    result = cli("train", "--resume", str(seed_dir), "--no-progress", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "resuming from" in result.stdout and "at step 32" in result.stdout
    with (seed_dir / "progress.csv").open() as handle:
        steps = [int(row["time/total_timesteps"]) for row in csv.DictReader(handle)]
    assert steps == sorted(set(steps)) and steps[-1] == 96 and len(steps) == 6

    result = cli("eval", str(seed_dir), "--episodes", "3", "--deterministic", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "mean return" in result.stdout and result.stdout.count("\n") >= 5

    result = cli("plot", "runs/tv", "--out", "plots/curves.png", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "plots/curves.png").stat().st_size > 1000
    assert "runs/tv" in (tmp_path / "plots/curves.csv").read_text()


def test_eval_video(tmp_path):
    result = cli(
        "train",
        "mamujoco/Swimmer-2x1-v0",
        "--algo",
        "mappo",
        "--steps",
        "16",
        "--out",
        "runs/sw",
        "--set",
        "env_kwargs={max_episode_steps: 5}",
        *TINY,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    result = cli("eval", "runs/sw/seed-0", "--episodes", "1", "--video", "sw.gif", cwd=tmp_path)
    assert result.returncode == 0, f"(`make gl` installs headless GL) {result.stderr}"
    assert (tmp_path / "sw.gif").stat().st_size > 1000 and "frames" in result.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "toy/TwoVariabl-v0", "--out", "x"], "Did you mean: toy/TwoVariable-v0"),
        (["train", "toy/TwoVariable-v0", "--algo", "ppo", "--out", "x"], "invalid choice: 'ppo'"),
        (
            ["train", "toy/TwoVariable-v0", "--preset", "fast", "--out", "x"],
            "preset='fast' is not allowed for toy/TwoVariable-v0; use 'paper' (its reference hyperparameters)",
        ),
        (
            ["train", "mamujoco/HalfCheetah-2x3-v0", "--preset", "grl3", "--out", "x"],
            "use 'paper' (its reference hyperparameters, regime 'grl2') or one of its regimes ['grl2', 'harl']",
        ),
        (["train", "toy/TwoVariable-v0", "--set", "bogus=1", "--out", "x"], "known keys:"),
        (["train", "toy/TwoVariable-v0", "--set", "ppo.bogus=1", "--out", "x"], "known ppo keys:"),
        (["train", "toy/TwoVariable-v0", "--set", "novalue", "--out", "x"], "--set takes key=value"),
        (["train", "toy/TwoVariable-v0", "--config", "missing.yaml", "--out", "x"], "cannot read config file"),
        (["train", "toy/TwoVariable-v0", "--seeds", "0,a", "--out", "x"], "comma-separated integers"),
        (["train", "--resume", "nowhere"], "cannot resume nowhere: it does not exist"),
        (["eval", "nowhere"], "does not exist"),
        (["plot", "nowhere"], "does not exist"),
        (["train"], "give an ENV_ID"),
    ],
)
def test_bad_arguments_exit_with_one_line(tmp_path, args, message):
    result = cli(*args, cwd=tmp_path)
    assert result.returncode != 0
    assert message in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize(
    "preset, epochs, clip, rollouts",
    [("paper", 5, 0.2, 100), ("grl2", 5, 0.2, 100), ("harl", 15, 0.05, 256)],  # HalfCheetah 2x3's grl2: 100 x 10
)
def test_preset_names_a_regime_and_lookahead_follows_it(preset, epochs, clip, rollouts):
    from marl_lookahead.algos import LookaheadConfig
    from marl_lookahead.cli import _train_config, build_parser

    env = "mamujoco/HalfCheetah-2x3-v0"
    args = build_parser().parse_args(["train", env, "--preset", preset, "--lookahead", "--out", "x"])
    config = _train_config(args)
    ppo, critic = config["ppo"], config["critic_kwargs"]
    assert (ppo["n_epochs"], ppo["clip_range"], critic["n_epochs"], critic["clip_range_vf"]) == (epochs, clip) * 2
    assert config["algo"] == "happo" and config["lookahead"]["twin"]["model_rollouts"] == rollouts
    regime = None if preset == "paper" else preset
    assert LookaheadConfig.from_dict(config["lookahead"]) == LookaheadConfig.for_env(env, regime=regime)
    plain = _train_config(build_parser().parse_args(["train", env, "--preset", preset, "--out", "x"]))
    assert "lookahead" not in plain and plain["ppo"] == config["ppo"]
    bare = _train_config(build_parser().parse_args(["train", env, "--lookahead", "--out", "x"]))
    assert bare["lookahead"] is True and bare["ppo"] == {}  # no preset: the Trainer's defaults


def test_config_file_unknown_key(tmp_path):
    (tmp_path / "run.yaml").write_text("algo: happo\nlearning_rat: 0.1\n")
    result = cli("train", "toy/TwoVariable-v0", "--config", "run.yaml", "--out", "x", cwd=tmp_path)
    assert result.returncode == 2 and "unknown config key(s) ['learning_rat']" in result.stderr
    (tmp_path / "bad.yaml").write_text("algo: [unclosed\n")
    result = cli("train", "toy/TwoVariable-v0", "--config", "bad.yaml", "--out", "x", cwd=tmp_path)
    assert result.returncode == 2 and "cannot read config file" in result.stderr
