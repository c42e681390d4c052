"""SB3 adapter checks, the centralized critic and the presets."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import A2C, PPO
from torch import nn

from marl_lookahead.algos import CentralCritic, ValueNorm, agent_models, check_models, clone_models, presets
from marl_lookahead.algos.mlp_grad import Mlp
from marl_lookahead.algos.policies import shared_hyperparameters
from marl_lookahead.algos.presets import preset_envs
from stubs import Spaces

HETERO = Spaces(
    {
        "agent_0": spaces.Box(-np.inf, np.inf, (9,), np.float64),
        "agent_1": spaces.Box(-np.inf, np.inf, (8,), np.float64),
    },
    {"agent_0": spaces.Box(-1, 1, (1,), np.float32), "agent_1": spaces.Discrete(4)},
)


def small(**kwargs):
    return agent_models(HETERO, seed=0, n_steps=8, batch_size=8, policy_kwargs=dict(net_arch=[8]), **kwargs)


def test_agent_models_builds_one_stock_ppo_per_agent_with_its_spaces():
    models = small()
    assert set(models) == {"agent_0", "agent_1"}
    for agent, model in models.items():
        assert type(model) is PPO
        assert model.observation_space == HETERO.observation_space(agent)
        assert model.action_space == HETERO.action_space(agent)
        assert model.n_steps == 8
    check_models(models, HETERO)
    w0 = models["agent_0"].policy.mlp_extractor.policy_net[0].weight
    again = small()["agent_0"].policy.mlp_extractor.policy_net[0].weight
    assert th.equal(w0, again)  # seeded
    one_step = agent_models(HETERO, n_steps=1, batch_size=4)  # SB3 alone refuses n_steps * n_envs == 1
    assert one_step["agent_0"].n_steps == 1


def test_agent_models_rejects_what_it_builds_itself():
    with pytest.raises(ValueError, match="do not pass policy="):
        agent_models(HETERO, policy="CnnPolicy")


def test_check_models_names_agent_and_mismatch():
    models = small()
    with pytest.raises(ValueError, match=r"missing: \['agent_1'\], unknown: \['agent_9'\]"):
        check_models({"agent_0": models["agent_0"], "agent_9": models["agent_1"]}, HETERO)
    swapped = {"agent_0": models["agent_1"], "agent_1": models["agent_0"]}
    with pytest.raises(ValueError, match=r"agent_0: model observation space .* shape \(8,\) vs \(9,\)"):
        check_models(swapped, HETERO)
    other_bounds = Spaces(
        {a: HETERO.observation_space(a) for a in HETERO.possible_agents},
        {"agent_0": spaces.Box(-2, 2, (1,), np.float32), "agent_1": spaces.Discrete(4)},
    )
    with pytest.raises(ValueError, match="agent_0: model action space .* bounds"):
        check_models(models, other_bounds)
    with pytest.raises(TypeError, match="agent_1: expected a stable_baselines3.PPO model, got A2C"):
        check_models({**models, "agent_1": A2C("MlpPolicy", models["agent_1"].env)}, HETERO)
    with pytest.raises(TypeError, match="models must be a dict"):
        check_models([models["agent_0"]], HETERO)


def test_unsupported_models_are_rejected_with_reason():
    models = small()
    sde = PPO("MlpPolicy", models["agent_0"].env, use_sde=True, n_steps=8, batch_size=8)
    with pytest.raises(ValueError, match="agent_0: use_sde=True"):
        check_models({**models, "agent_0": sde}, HETERO)

    class RecurrentPPO:  # stands in for sb3_contrib's class, which is not installed
        pass

    class MaskablePPO(PPO):
        pass

    with pytest.raises(ValueError, match="agent_1: recurrent policies"):
        check_models({**models, "agent_1": RecurrentPPO()}, HETERO)
    masked = MaskablePPO("MlpPolicy", models["agent_1"].env, n_steps=8, batch_size=8)
    with pytest.raises(ValueError, match="agent_1: maskable policies"):
        check_models({**models, "agent_1": masked}, HETERO)


def test_infinite_box_actions_and_unsupported_spaces_are_rejected():
    inf = Spaces({"agent_0": spaces.Box(-1, 1, (2,))}, {"agent_0": spaces.Box(-np.inf, np.inf, (2,))})
    with pytest.raises(ValueError, match="agent_0: Box action space .* infinite bounds"):
        agent_models(inf)
    multi = Spaces({"agent_0": spaces.Box(-1, 1, (2,))}, {"agent_0": spaces.MultiBinary(3)})
    with pytest.raises(ValueError, match="agent_0: action space MultiBinary.*allowed: Box"):
        agent_models(multi)


def test_shared_hyperparameters_conflict_or_override():
    models = small()
    models["agent_1"].gamma = 0.9
    with pytest.raises(ValueError, match=r"gamma differs between agents .*'agent_1': 0.9.*pass gamma="):
        shared_hyperparameters(models)
    resolved = shared_hyperparameters(models, gamma=0.95, n_steps=16)
    assert resolved == {"gamma": 0.95, "gae_lambda": 0.95, "n_steps": 16}
    assert all(m.gamma == 0.95 and m.n_steps == 16 for m in models.values())


def test_clone_models_are_independent():
    models = small()
    clones = clone_models(models)
    for agent in models:
        assert clones[agent] is not models[agent] and clones[agent].env is models[agent].env
        with th.no_grad():
            clones[agent].policy.action_net.weight.add_(1.0)
        assert not th.equal(clones[agent].policy.action_net.weight, models[agent].policy.action_net.weight)
        opt_params = clones[agent].policy.optimizer.param_groups[0]["params"]
        assert any(p is clones[agent].policy.action_net.weight for p in opt_params)


def test_value_norm_tracks_exact_mean_and_variance():
    norm = ValueNorm(min_std=1e-6)
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=n) for n in (5, 17, 1, 40)]
    for chunk in chunks:
        norm.update(th.as_tensor(chunk))
    everything = np.concatenate(chunks)
    assert norm.mean.item() == pytest.approx(everything.mean(), rel=1e-12)
    assert norm.var.item() == pytest.approx(everything.var(), rel=1e-12)
    x = th.as_tensor(everything)
    th.testing.assert_close(norm.denormalize(norm.normalize(x)), x)


@pytest.mark.parametrize("options", [{}, {"clip_range_vf": 0.2}, {"huber_delta": 1.0}, {"value_norm": False}])
def test_critic_fits_a_value_function(options):
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    states = rng.normal(size=(256, 3)).astype(np.float32)
    targets = 50.0 + 10.0 * states[:, 0] - 5.0 * states[:, 1]
    critic = CentralCritic(3, net_arch=[32], learning_rate=1e-2, n_epochs=10, batch_size=64, **options)
    first = critic.fit(states, targets, rng)
    for _ in range(30):
        last = critic.fit(states, targets, rng)
    assert last["explained_variance"] > 0.9 > first["explained_variance"]
    assert critic.predict(states).shape == (256,)
    assert critic.predict(states.reshape(16, 16, 3)).shape == (16, 16)


@pytest.mark.parametrize("options", [{}, {"clip_range_vf": 0.2}, {"value_norm": False}])
def test_critic_fit_with_given_values_equals_its_own_forward(options, monkeypatch):
    """fit(values=predict(states)) skips one forward pass and changes nothing, bit for bit."""
    rng = np.random.default_rng(0)
    states, targets = rng.normal(size=(64, 3)), rng.normal(size=64)
    critics = []
    for given in (False, True):
        th.manual_seed(0)
        critic = CentralCritic(3, net_arch=[16], batch_size=16, **options)
        for seed in range(3):  # later fits run on moved value-norm statistics
            values = critic.predict(states) if given else None
            stats = critic.fit(states, targets, np.random.default_rng(seed), values=values)
        critics.append((critic, stats))
    (plain, plain_stats), (reused, reused_stats) = critics
    assert reused_stats == plain_stats
    for key, tensor in plain.state_dict().items():
        assert th.equal(tensor, reused.state_dict()[key]), key
    calls, minibatch_passes = [], []
    reused.register_forward_hook(lambda *_: calls.append(1))
    forward = Mlp.forward
    monkeypatch.setattr(Mlp, "forward", lambda self, x: minibatch_passes.append(1) or forward(self, x))
    reused.fit(states, targets, rng, values=reused.predict(states))
    assert len(calls) == 1  # predict; fit adds no pass of its own over the batch
    assert len(minibatch_passes) == reused.config["n_epochs"] * 4  # one per minibatch (by hand, mlp_grad.py)


def test_critic_checkpoint_restores_exactly():
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    states, targets = rng.normal(size=(32, 3)), rng.normal(size=32)
    critic = CentralCritic(3, net_arch=[8], batch_size=8)
    critic.fit(states, targets, rng)
    other = CentralCritic(3, net_arch=[8], batch_size=8)
    other.restore(critic.checkpoint())
    np.testing.assert_array_equal(other.predict(states), critic.predict(states))
    critic.fit(states, targets, np.random.default_rng(1))
    other.fit(states, targets, np.random.default_rng(1))
    np.testing.assert_array_equal(other.predict(states), critic.predict(states))  # optimizer state too
    with pytest.raises(ValueError, match="critic checkpoint config"):
        CentralCritic(3, net_arch=[16]).restore(critic.checkpoint())


def test_critic_rejects_bad_arguments():
    with pytest.raises(ValueError, match="learning_rate=-1"):
        CentralCritic(3, learning_rate=-1)
    with pytest.raises(ValueError, match="activation='gelu' is not allowed"):
        CentralCritic(3, activation="gelu")
    with pytest.raises(ValueError, match="batch_size=0"):
        CentralCritic(3, batch_size=0)


def test_presets_cover_the_paper_tasks():
    tasks = {
        f"mamujoco/{t}-v0"
        for t in ("HalfCheetah-2x3", "HalfCheetah-6x1", "Ant-2x4", "Ant-4x2", "Walker2d-2x3", "Hopper-3x1")
    }
    assert tasks <= set(preset_envs())
    cheetah = presets("mamujoco/HalfCheetah-2x3-v0", algo="happo", regime="harl")  # HARL's tuned values
    assert cheetah["ppo"]["clip_range"] == 0.05 and cheetah["ppo"]["n_epochs"] == 15
    assert cheetah["trainer"]["algo"] == "happo"
    default = presets("mamujoco/HalfCheetah-2x3-v0", algo="happo")  # its default regime, grl2
    assert default["ppo"]["clip_range"] == 0.2 and default["ppo"]["n_epochs"] == 5
    ant = presets("mamujoco/Ant-2x4-v0", algo="mappo", regime="harl")
    assert ant["ppo"]["clip_range"] == 0.2 and ant["ppo"]["learning_rate"] == 5e-4
    assert ant["ppo"]["policy_kwargs"]["net_arch"] == [128, 128, 128]
    assert ant["ppo"]["policy_kwargs"]["activation_fn"] is nn.ReLU
    assert np.exp(ant["ppo"]["policy_kwargs"]["log_std_init"]) == pytest.approx(0.37, abs=0.01)
    assert ant["ppo"]["batch_size"] == ant["trainer"]["n_envs"] * ant["ppo"]["n_steps"]  # one minibatch
    assert (ant["ppo"]["ent_coef"], ant["ppo"]["max_grad_norm"], ant["ppo"]["gamma"]) == (0.01, 10.0, 0.99)
    assert presets("mamujoco/Ant-2x4-v0")["ppo"]["clip_range"] == 0.2  # returned copies are independent
    assert presets("mamujoco/HalfCheetah-6x1-v0") == presets("mamujoco/HalfCheetah-6x1-v0", regime="harl")  # unscreened
    with pytest.raises(ValueError, match="no preset for env 'toy/Nope-v0'"):
        presets("toy/Nope-v0")
    with pytest.raises(ValueError, match="algo='dqn' is not allowed"):
        presets("toy/TwoVariable-v0", algo="dqn")


SCREENED = {  # the HAPPO screen's choice per suite task: (default regime, normalization on)
    "HalfCheetah-2x3": ("grl2", True), "HalfCheetah-3x2": ("grl2", True), "Ant-2x4": ("grl2", True),
    "Ant-4x2": ("grl2", True), "Walker2d-2x3": ("grl2", False), "Hopper-3x1": ("grl2", True),
}  # fmt: skip


@pytest.mark.parametrize("task", sorted(SCREENED))
def test_screened_tasks_default_to_the_measured_regime_and_normalization(task):
    from marl_lookahead.algos.presets import default_regime

    env = f"mamujoco/{task}-v0"
    regime, normalized = SCREENED[task]
    assert default_regime(env) == regime
    trainer = presets(env)["trainer"]
    assert trainer.get("normalize_observations", False) is normalized
    assert trainer.get("normalize_reward", False) is normalized
    harl = presets(env, regime="harl")["trainer"]  # a task's own regime overrides never reach harl
    assert "normalize_observations" not in harl and "normalize_reward" not in harl
    walker = "mamujoco/Walker2d-2x3-v0"  # grl2 there takes HARL's default learning rate; harl keeps the task's
    assert (
        presets(walker)["ppo"]["learning_rate"] == presets(walker)["trainer"]["critic_kwargs"]["learning_rate"] == 5e-4
    )
    assert presets(walker, regime="harl")["ppo"]["learning_rate"] == 1e-3


def test_a_task_naming_an_unknown_regime_is_refused(tmp_path, monkeypatch):
    import importlib

    presets_module = importlib.import_module("marl_lookahead.algos.presets")  # the package's `presets` is the function
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "mamujoco.yaml").write_text(
        "defaults: {ppo: {}, trainer: {}, lookahead: {}}\n"
        "tasks:\n  mamujoco/Ant-2x4-v0: {regimes: {fast: {ppo: {n_epochs: 1}}}}\n"
        "regimes: {harl: {}, grl2: {}}\n"
    )
    monkeypatch.setattr(presets_module, "CONFIG_FILES", ("mamujoco.yaml",))
    monkeypatch.setattr(presets_module.resources, "files", lambda package: tmp_path)
    presets_module._tasks.cache_clear()
    try:
        with pytest.raises(
            ValueError, match=r"mamujoco/Ant-2x4-v0 names regime 'fast'; its regimes: \['grl2', 'harl'\]"
        ):
            presets_module._tasks()
    finally:
        presets_module._tasks.cache_clear()
