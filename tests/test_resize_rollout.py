"""runs.resize_rollout: smaller iterations keep the preset's number of minibatches (demo and example)."""

import pytest

from marl_lookahead import runs

ENV = "mamujoco/HalfCheetah-2x3-v0"


@pytest.mark.parametrize(("preset", "batch_size"), [("paper", 50), ("harl", 2000)])  # grl2: 40; harl: 1
def test_resize_rollout_keeps_the_minibatches(preset, batch_size):
    config = runs.preset_config(ENV, "happo", preset)
    resized = runs.resize_rollout(config, 10, 200)
    assert (resized["n_envs"], resized["ppo"]["n_steps"]) == (10, 200)
    assert resized["ppo"]["batch_size"] == resized["critic_kwargs"]["batch_size"] == batch_size
    assert config["n_envs"] * config["ppo"]["n_steps"] == 4000  # the input is left as it was
    assert config["ppo"]["batch_size"] == config["critic_kwargs"]["batch_size"] == batch_size * 2


def test_resize_rollout_refuses_fewer_steps_than_minibatches():
    with pytest.raises(ValueError, match="2 \\* 10 = 20 steps is too few .* 40 minibatches"):
        runs.resize_rollout(runs.preset_config(ENV, "happo"), 2, 10)
