"""The centralized critic trains in the agents' epochs and minibatches unless critic_kwargs says otherwise."""

import json

import pytest

from marl_lookahead.algos import Trainer, agent_models, presets
from marl_lookahead.algos.presets import preset_envs, preset_regimes

ENV = "toy/TwoVariable-v0"


def _trainer(critic_kwargs=None, **ppo):
    models = agent_models(ENV, seed=0, n_steps=4, policy_kwargs=dict(net_arch=[8]), **ppo)
    return Trainer(
        ENV, models, "happo", n_envs=2, seed=0, verbose=0, critic_kwargs={"net_arch": [8], **(critic_kwargs or {})}
    )


def test_critic_follows_the_agents_and_checkpoints_say_so(tmp_path):
    with _trainer(n_epochs=3, batch_size=6) as trainer:
        assert (trainer.critic.config["n_epochs"], trainer.critic.config["batch_size"]) == (3, 6)
        assert trainer.critic_from_agents == {"n_epochs": 3, "batch_size": 6}
        trainer.learn(8)
        trainer.save(tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "trainer.json").read_text())
    assert saved["critic_from_agents"] == {"n_epochs": 3, "batch_size": 6}
    assert saved["config"]["critic_kwargs"]["n_epochs"] == 3
    with Trainer.load(tmp_path / "ckpt", verbose=0) as resumed:
        assert resumed.critic.config["batch_size"] == 6
        assert resumed.critic_from_agents == {"n_epochs": 3, "batch_size": 6}


def test_critic_kwargs_override_the_agents():
    with _trainer({"n_epochs": 2}, n_epochs=3, batch_size=6) as trainer:
        assert (trainer.critic.config["n_epochs"], trainer.critic.config["batch_size"]) == (2, 6)
        assert trainer.critic_from_agents == {"batch_size": 6}


def test_agents_that_disagree_give_the_first_agents_value_with_a_warning():
    models = agent_models(ENV, seed=0, n_steps=4, n_epochs=3, batch_size=6, policy_kwargs=dict(net_arch=[8]))
    models["agent_1"].n_epochs = 7
    with pytest.warns(UserWarning, match=r"n_epochs differ \(\{'agent_0': 3, 'agent_1': 7\}\).*agent_0's n_epochs=3"):
        trainer = Trainer(ENV, models, "mappo", n_envs=2, seed=0, verbose=0, critic_kwargs={"net_arch": [8]})
    with trainer:
        assert trainer.critic.config["n_epochs"] == 3


@pytest.mark.parametrize("env_id", [e for e in preset_envs() if e.startswith("mamujoco/")])
def test_mamujoco_presets_set_the_critic_explicitly(env_id):
    """Their results cannot change with the new default: the critic's epochs and minibatch are given, in
    the default regime and in every named one."""
    for regime in (None, *preset_regimes(env_id)):
        cfg = presets(env_id, regime=regime)
        critic = cfg["trainer"]["critic_kwargs"]
        assert {"n_epochs", "batch_size"} <= set(critic)
        assert (critic["n_epochs"], critic["batch_size"]) == (cfg["ppo"]["n_epochs"], cfg["ppo"]["batch_size"])
