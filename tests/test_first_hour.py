"""Small things a new user meets first: error messages, plot labels, the rounding of --steps, packaging."""

import sys

import pytest

from marl_lookahead import runs
from marl_lookahead.cli import _print_result
from marl_lookahead.plotting import curve_label, plot_title

if sys.version_info >= (3, 11):
    import tomllib
else:  # tomllib is new in 3.11; tomli (the test extra on 3.10) is the same parser
    import tomli as tomllib


def test_unknown_ppo_key_lists_only_public_arguments():
    with pytest.raises(runs.ConfigError, match="unknown ppo key") as error:
        runs.validate({"ppo": {"bogus": 1}})
    assert "learning_rate" in str(error.value) and "_init_setup_model" not in str(error.value)
    with pytest.raises(runs.ConfigError, match="_init_setup_model"):
        runs.validate({"ppo": {"_init_setup_model": False}})


def test_plot_labels_say_what_they_show(tmp_path):
    assert curve_label("runs/hc", 1) == "hc (1 seed)" and curve_label("runs/hc", 3) == "hc (3 seeds)"
    seed = tmp_path / "hc" / "seed-0"
    seed.mkdir(parents=True)
    (seed / "progress.csv").write_text("time/total_timesteps,rollout/ep_rew_mean\n10,1.0\n")
    (seed / "config.yaml").write_text("env: toy/TwoVariable-v0\n")
    title = plot_title([tmp_path / "hc"])
    assert title.startswith("toy/TwoVariable-v0\n") and "training episodes' mean return" in title
    assert "deterministic" in title


def test_train_says_when_whole_iterations_ran_past_steps(capsys):
    result = {"run_dir": "runs/x/seed-0", "steps": 6144, "evaluation": {"mean_return": 1.0, "std_return": 0.0}}
    result["evaluation"]["returns"] = [1.0]
    _print_result(result, 6000)
    assert "6144 steps (6000 requested, rounded up to whole iterations" in capsys.readouterr().out
    _print_result(result, 6144)
    assert "requested" not in capsys.readouterr().out


def test_license_is_an_spdx_string():
    from pathlib import Path

    project = tomllib.loads((Path(__file__).parent.parent / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT"  # a TOML table is deprecated in setuptools >= 77
