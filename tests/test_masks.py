"""Action masks end to end: vector-env batching, MaskablePPO sampling and updates, the twin's masks
(env rule and learned classifier) and the trainer learning the masked lane game."""

import csv

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO

import marl_lookahead as ml
from marl_lookahead.algos import (
    AgentBatch,
    CentralCritic,
    RolloutBatch,
    Trainer,
    UpdateConfig,
    agent_models,
    update_in_place,
)
from marl_lookahead.algos.rollout import RolloutCollector, sample_actions
from marl_lookahead.algos.update import _log_prob
from marl_lookahead.envs import register
from marl_lookahead.envs.toy import MaskedLanes
from marl_lookahead.model import BatchedModelEnv, DynamicsEnsemble, ModelParallelEnv, ModelVecEnv, ReplayBuffer
from marl_lookahead.model.masks import MaskClassifier
from stubs import Spaces, assert_same_state, resume_state

ENV = "toy/MaskedLanes-v0"
N_ENVS = 32
PPO_KWARGS = dict(learning_rate=3e-3, n_steps=2, batch_size=64, n_epochs=5, policy_kwargs=dict(net_arch=[32]))
CRITIC = dict(net_arch=[32], learning_rate=3e-3, n_epochs=5, batch_size=64)
LOOKAHEAD = dict(
    warmup_steps=1, model_rollouts=64, model_horizon=2, start_window=128, buffer_size=2000, fit_steps=20,
    first_fit_epochs=30, fit_batch_size=64, model_kwargs=dict(members=2, elites=2, hidden=[32]),
)  # fmt: skip


class NoRuleLanes(MaskedLanes):
    """The lane game without ``action_mask_from_state``: the twin must learn its masks."""

    action_mask_from_state = None


register("test/NoRuleLanes-v0", NoRuleLanes, override=True)


def masked_trainer(algo="mappo", env=ENV, lookahead=False, **kwargs):
    models = agent_models(env, seed=0, **{**PPO_KWARGS, **kwargs.pop("ppo", {})})
    lookahead = dict(LOOKAHEAD) if lookahead else False
    settings = dict(n_envs=N_ENVS, seed=0, verbose=0, critic_kwargs=CRITIC, lookahead=lookahead)
    return Trainer(env, models, algo, **settings, **kwargs)


def allowed(actions, masks):
    return bool(np.take_along_axis(masks, np.asarray(actions)[:, None], axis=1).all())


# ------------------------------------------------------------------ vector env
@pytest.mark.parametrize("backend", ["sync", "async"])
def test_vector_env_batches_masks_and_success_across_auto_resets(backend):
    seed, steps, successes = 3, 6, []
    singles = [MaskedLanes() for _ in range(3)]
    infos = [env.reset(seed=seed + i)[1] for i, env in enumerate(singles)]
    rng = np.random.default_rng(0)
    with ml.make_vec(ENV, 3, backend=backend, seed=seed) as vec:
        assert vec.has_action_masks
        _, info = vec.reset()
        for _ in range(steps):
            for i, single in enumerate(infos):
                for agent in vec.possible_agents:
                    expected = single[agent]["action_mask"] == 1
                    np.testing.assert_array_equal(info["action_masks"][agent][i], expected)
            assert all(mask.dtype == bool and mask.shape == (3, 3) for mask in info["action_masks"].values())
            actions = {  # a random allowed lane per copy
                agent: np.array([rng.choice(np.flatnonzero(row)) for row in info["action_masks"][agent]])
                for agent in vec.possible_agents
            }
            _, _, terminated, _, info = vec.step(actions)
            expected_success = np.full(3, np.nan)
            for i, env in enumerate(singles):
                _, _, terms, _, infos[i] = env.step({a: actions[a][i] for a in vec.possible_agents})
                if terms["agent_0"]:
                    expected_success[i] = infos[i]["agent_0"]["success"]
                    infos[i] = env.reset()[1]  # the vector env's masks are the new episode's
            np.testing.assert_array_equal(info["episode_success"], expected_success)
            successes += expected_success[terminated].tolist()
        assert set(successes) == {0.0, 1.0}  # auto-resets with both outcomes were checked


def test_unmasked_vector_env_has_no_mask_key_and_nan_success():
    with ml.make_vec("toy/CookPurchaser-v0", 2, seed=0) as vec:
        _, info = vec.reset()
        assert not vec.has_action_masks and "action_masks" not in info
        _, _, terminated, _, info = vec.step({"agent_0": np.array([0, 1]), "agent_1": np.array([0, 1])})
        assert terminated.all() and "action_masks" not in info
        assert np.isnan(info["episode_success"]).all()


# ------------------------------------------------------------------ sampling and the update
def masked_models(**kwargs):
    source = Spaces(
        {a: spaces.Box(-np.inf, np.inf, (4,), np.float32) for a in ("agent_0", "agent_1")},
        {a: spaces.Discrete(5) for a in ("agent_0", "agent_1")},
    )
    settings = dict(n_steps=4, batch_size=32, policy_kwargs=dict(net_arch=[8]))
    return agent_models(source, seed=0, masked=True, **settings, **kwargs)


def random_masks(rng, n, n_actions=5):
    masks = rng.random((n, n_actions)) < 0.4
    masks[np.arange(n), rng.integers(n_actions, size=n)] = True  # never all-false
    return masks


def hand_log_prob(model, obs, actions, masks):
    """log softmax of the policy's logits over the allowed actions only."""
    policy = model.policy
    with th.no_grad():
        features = policy.extract_features(th.as_tensor(obs))
        logits = policy.action_net(policy.mlp_extractor.forward_actor(features))
    logits = logits.masked_fill(~th.as_tensor(masks), -th.inf)
    return th.log_softmax(logits, dim=1).gather(1, th.as_tensor(actions)[:, None])[:, 0].numpy()


def test_masked_actions_are_never_sampled_and_log_probs_are_masked():
    models = masked_models()
    rng = np.random.default_rng(0)
    obs = {a: rng.normal(size=(4000, 4)).astype(np.float32) for a in models}
    masks = {a: random_masks(rng, 4000) for a in models}
    actions, logp = sample_actions(models, obs, masks=masks)
    greedy, _ = sample_actions(models, obs, deterministic=True, masks=masks)
    unmasked, _ = sample_actions(models, obs)
    for agent, model in models.items():
        assert allowed(actions[agent], masks[agent]) and allowed(greedy[agent], masks[agent])
        assert not allowed(unmasked[agent], masks[agent])  # the masks do forbid likely actions
        expected = hand_log_prob(model, obs[agent], actions[agent], masks[agent])
        np.testing.assert_allclose(logp[agent], expected, atol=1e-5)


def masked_batch(models, rng, t=4, n=8):
    agents = {}
    for agent, model in models.items():
        obs = rng.normal(size=(t * n, 4)).astype(np.float32)
        masks = random_masks(rng, t * n)
        actions, logp = sample_actions({agent: model}, {agent: obs}, masks={agent: masks})
        agents[agent] = AgentBatch(
            obs.reshape(t, n, 4), obs.reshape(t, n, 4), actions[agent].reshape(t, n),
            logp[agent].reshape(t, n), masks.reshape(t, n, 5),
        )  # fmt: skip
    return RolloutBatch(
        agents, rng.normal(size=(t, n, 3)).astype(np.float32), rng.normal(size=(t, n, 3)).astype(np.float32),
        rng.normal(size=(t, n)), rng.random((t, n)) < 0.2, np.zeros((t, n), bool),
    )  # fmt: skip


@pytest.mark.parametrize("algo", ["mappo", "happo"])
def test_update_uses_the_stored_masks(algo):
    models, rng = masked_models(), np.random.default_rng(1)
    batch = masked_batch(models, rng)
    part = batch.agents["agent_0"]
    flat = (th.as_tensor(part.obs.reshape(32, 4)), th.as_tensor(part.actions.reshape(32)))
    mask = th.as_tensor(part.action_mask.reshape(32, 5))
    expected = hand_log_prob(models["agent_0"], *(x.numpy() for x in flat), mask.numpy())
    np.testing.assert_allclose(_log_prob(models["agent_0"], *flat, mask).numpy(), expected, atol=1e-5)
    critic, config = CentralCritic(3, net_arch=[8]), UpdateConfig(algo)
    _, stats = update_in_place(models, critic, batch, config, np.random.default_rng(0))
    # mu = start: start log-probs under the same masks as the behaviour's give a joint ratio of exactly 1
    assert stats.rho["mean"] == pytest.approx(1.0, abs=1e-6)
    assert stats.rho["max"] == pytest.approx(1.0, abs=1e-6)
    changed = _log_prob(models["agent_0"], *flat, mask)
    assert not th.allclose(changed, th.as_tensor(expected))  # the masked policy did move
    bare = RolloutBatch(
        {a: AgentBatch(p.obs, p.next_obs, p.actions, p.log_prob) for a, p in batch.agents.items()},
        batch.state, batch.next_state, batch.reward, batch.terminated, batch.truncated,
    )  # fmt: skip
    with pytest.raises(ValueError, match="agent_0: a MaskablePPO model needs a batch with action masks"):
        update_in_place(models, critic, bare, config, np.random.default_rng(0))


def test_plain_ppo_on_a_masked_env_and_maskable_on_an_unmasked_env_are_rejected():
    plain = agent_models(ENV, masked=False, seed=0, n_steps=2, batch_size=4)
    assert all(type(model) is PPO for model in plain.values())
    with pytest.raises(
        ValueError,
        match="agent_0: the env gives action masks, so every agent must be an sb3_contrib.MaskablePPO model.*got PPO",
    ):
        Trainer(ENV, plain, verbose=0)
    maskable = agent_models("toy/CookPurchaser-v0", masked=True, seed=0, n_steps=2, batch_size=4)
    with pytest.raises(ValueError, match="agent_0: maskable policies .* need an env that gives action masks"):
        Trainer("toy/CookPurchaser-v0", maskable, verbose=0)
    with pytest.raises(ValueError, match="agent_0: the env gives action masks, which need Discrete actions"):
        agent_models("toy/TwoVariable-v0", masked=True)


# ------------------------------------------------------------------ the twin
def fitted_twin(env, masks=True, steps=300):
    buffer = ReplayBuffer.for_env(env, 1000, masks=masks)
    buffer.collect(env, steps=steps, seed=0)
    dynamics = DynamicsEnsemble.for_env(env, members=2, elites=1, hidden=(16,), seed=0)
    dynamics.fit(buffer, max_epochs=5)
    return buffer, dynamics


def test_twin_masks_follow_the_env_rule_and_model_rollouts_respect_them():
    env = MaskedLanes()
    buffer, dynamics = fitted_twin(env)
    twin = BatchedModelEnv(env, dynamics, buffer, horizon=2, batch_size=64, seed=0)
    models = agent_models(ENV, seed=0, n_steps=2, batch_size=64)
    collector = RolloutCollector(ModelVecEnv(twin), seed=0)
    batch, _, _ = collector.collect(models, 6)
    states = batch.state.reshape(-1, 7)
    for agent, part in batch.agents.items():
        masks = part.action_mask.reshape(-1, 3)
        np.testing.assert_array_equal(masks, env.action_mask_from_state(agent, states))
        assert allowed(part.actions.reshape(-1), masks)
    rule = env.action_mask_from_state("agent_1", twin.state().numpy())
    np.testing.assert_array_equal(twin.action_masks["agent_1"].numpy(), rule)
    single = ModelParallelEnv(env, dynamics, buffer, horizon=2, seed=0)
    _, infos = single.reset()
    for _ in range(3):
        for agent in env.possible_agents:
            rule = env.action_mask_from_state(agent, single.state()[None])[0]
            np.testing.assert_array_equal(infos[agent]["action_mask"], rule.astype(np.int8))
        lanes = {a: int(np.flatnonzero(infos[a]["action_mask"])[0]) for a in env.possible_agents}
        _, _, terms, truncs, infos = single.step(lanes)
        if terms["agent_0"] or truncs["agent_0"]:
            _, infos = single.reset()


def test_twin_learns_masks_when_the_env_has_no_rule(tmp_path):
    env = NoRuleLanes()
    buffer, dynamics = fitted_twin(env, steps=600)
    with pytest.raises(ValueError, match="no action_mask_from_state.*pass mask_model="):
        BatchedModelEnv(env, dynamics, buffer)
    classifier = MaskClassifier(buffer.signature, seed=0)
    assert classifier.fit(buffer, steps=300, batch_size=64) == 0.0  # every stored mask is predicted exactly
    twin = BatchedModelEnv(env, dynamics, buffer, horizon=2, batch_size=64, seed=0, mask_model=classifier)
    _, info = twin.reset()
    rule = MaskedLanes().action_mask_from_state
    for agent in env.possible_agents:  # start states are buffer states: the true masks
        np.testing.assert_array_equal(info["action_masks"][agent].numpy(), rule(agent, info["state"].numpy()))
    for _ in range(3):  # model states: the classifier's masks, of the returned (restarted) states
        lanes = {a: info["action_masks"][a].float().argmax(1) for a in env.possible_agents}
        _, _, _, _, info = twin.step(lanes)
        predicted = classifier.predict(info["state"])
        for agent in env.possible_agents:
            assert th.equal(info["action_masks"][agent], predicted[agent])
            assert th.equal(twin.action_masks[agent], predicted[agent])
    garbage = classifier.predict(th.randn(500, 7) * 10)
    assert all(mask.any(1).all() for mask in garbage.values())  # never a row that allows nothing
    buffer.save(tmp_path / "buffer.npz")
    loaded = ReplayBuffer.load(tmp_path / "buffer.npz")
    assert loaded.has_masks
    for agent in env.possible_agents:
        np.testing.assert_array_equal(loaded.all().masks[agent], buffer.all().masks[agent])
    with pytest.raises(ValueError, match="this buffer stores action masks; pass masks="):
        data = buffer.recent(2)
        buffer.add_batch(
            data.state,
            data.obs,
            data.actions,
            data.reward,
            data.next_state,
            data.next_obs,
            data.terminated,
            data.truncated,
        )


# ------------------------------------------------------------------ the trainer
@pytest.mark.parametrize("algo, lookahead", [("mappo", False), ("happo", False), ("happo", True)])
def test_trainer_learns_the_masked_lane_game(tmp_path, algo, lookahead):
    with masked_trainer(algo, lookahead=lookahead, log_dir=str(tmp_path), log_formats=["csv"]) as trainer:
        assert all(type(model).__name__ == "MaskablePPO" for model in trainer.models.values())
        before = trainer.evaluate(n_episodes=32)
        assert before["success_rate"] < 0.5
        for _ in range(8):
            trainer.learn(2 * N_ENVS)
            result = trainer.evaluate(n_episodes=32)
            if result["success_rate"] == 1.0:
                break
        assert result["success_rate"] == 1.0, (algo, lookahead, trainer.num_timesteps, result)
        assert result["mean_return"] > before["mean_return"]
    with open(tmp_path / "progress.csv") as file:
        rows = list(csv.DictReader(file))
    assert all(0.0 <= float(row["rollout/success_rate"]) <= 1.0 for row in rows)
    if lookahead:
        assert float(rows[-1]["lookahead/active"]) == 1.0


@pytest.mark.parametrize("env, lookahead", [(ENV, False), ("test/NoRuleLanes-v0", True)])
def test_resume_with_masks_equals_uninterrupted_training(tmp_path, env, lookahead):
    kwargs = dict(env=env, lookahead=lookahead, ppo=dict(n_steps=3))  # 2-step episodes: mid-episode saves
    with masked_trainer("happo", **kwargs) as one_run:
        one_run.learn(4 * 3 * N_ENVS)
        expected = resume_state(one_run)
    with masked_trainer("happo", **kwargs) as first:
        first.learn(2 * 3 * N_ENVS)
        first.save(tmp_path / "ckpt")
    with Trainer.load(tmp_path / "ckpt", verbose=0) as resumed:
        assert type(resumed.models["agent_0"]).__name__ == "MaskablePPO"
        assert (resumed.lookahead_config is not None and resumed.forecast.twin.mask_model is not None) == lookahead
        resumed.learn(2 * 3 * N_ENVS)
        assert_same_state(resume_state(resumed), expected)
        assert list(resumed.successes) == list(one_run.successes)
