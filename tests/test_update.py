"""The update operator psi on hand-built batches (no env needed)."""

import copy
import hashlib

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.logger import Logger

from marl_lookahead.algos import (
    AgentBatch,
    CentralCritic,
    NonFiniteError,
    RolloutBatch,
    UpdateConfig,
    agent_models,
    clone_models,
    gae,
    update_in_place,
    vtrace,
)
from marl_lookahead.algos.rollout import sample_actions
from stubs import Spaces

T, N_ENVS, STATE_DIM = 4, 8, 3
BIG = 1e9  # max_grad_norm that never clips


def box(*shape, bound=1.0):
    return spaces.Box(-bound, bound, shape=shape, dtype=np.float32)


def make_models(n_agents=2, discrete=False, **kwargs):
    obs = {f"agent_{i}": box(3 + i, bound=np.inf) for i in range(n_agents)}
    act = {a: spaces.Discrete(3) if discrete else box(2) for a in obs}
    defaults = dict(
        n_steps=T,
        batch_size=T * N_ENVS,
        n_epochs=1,
        learning_rate=1e-2,
        max_grad_norm=BIG,
        ent_coef=0.01,
        policy_kwargs=dict(net_arch=[16]),
    )
    return agent_models(Spaces(obs, act), seed=0, **{**defaults, **kwargs})


def make_batch(models, seed=0, behaviour_noise=0.0):
    """A batch whose actions were sampled by the models; behaviour log-probs optionally perturbed."""
    rng = np.random.default_rng(seed)
    th.manual_seed(seed)
    n = T * N_ENVS
    agents = {}
    for agent, model in models.items():
        obs = rng.normal(size=(n, *model.observation_space.shape)).astype(np.float32)
        nxt = rng.normal(size=(n, *model.observation_space.shape)).astype(np.float32)
        actions, logp = sample_actions({agent: model}, {agent: obs})
        logp = logp[agent] + behaviour_noise * rng.normal(size=n).astype(np.float32)
        agents[agent] = AgentBatch(
            obs.reshape(T, N_ENVS, -1),
            nxt.reshape(T, N_ENVS, -1),
            actions[agent].reshape(T, N_ENVS, *actions[agent].shape[1:]),
            logp.reshape(T, N_ENVS),
        )
    terminated = rng.random((T, N_ENVS)) < 0.2
    return RolloutBatch(
        agents=agents,
        state=rng.normal(size=(T, N_ENVS, STATE_DIM)).astype(np.float32),
        next_state=rng.normal(size=(T, N_ENVS, STATE_DIM)).astype(np.float32),
        reward=rng.normal(size=(T, N_ENVS)),
        terminated=terminated,
        truncated=~terminated & (rng.random((T, N_ENVS)) < 0.2),
    )


def make_critic():
    th.manual_seed(1)
    return CentralCritic(STATE_DIM, net_arch=[16], batch_size=T * N_ENVS, n_epochs=2)


def normalized_advantages(critic, batch, log_rho=None, gamma=0.99, lam=0.95):
    """GAE on policy; V-trace (rho_bar = c_bar = 1) of the joint log-ratio otherwise."""
    args = (
        batch.reward,
        critic.predict(batch.state),
        critic.predict(batch.next_state),
        batch.terminated,
        batch.truncated,
    )
    if log_rho is None:
        _, adv = gae(*args, gamma, lam)
    else:
        _, adv = vtrace(*args, log_rho.reshape(T, N_ENVS).double().numpy(), gamma, lam)
    adv = adv.ravel()
    return th.as_tensor((adv - adv.mean()) / (adv.std(ddof=1) + 1e-8), dtype=th.float32)


def flat(agent_batch, model):
    obs = th.as_tensor(agent_batch.obs.reshape(T * N_ENVS, -1))
    actions = th.as_tensor(agent_batch.actions.reshape(T * N_ENVS, *agent_batch.actions.shape[2:]))
    if isinstance(model.action_space, spaces.Discrete):
        actions = actions.long()
    return obs, actions, th.as_tensor(agent_batch.log_prob.reshape(-1))


def log_prob(model, obs, actions):
    with th.no_grad():
        return model.policy.get_distribution(obs).log_prob(actions)


def reference_step(model, obs, actions, ref_logp, adv, weight, factor, n_epochs=1):
    """PPO's clipped surrogate written out directly: full-batch Adam steps on a copy of the model."""
    model = copy.deepcopy(model)
    eps = model.clip_range(1.0)
    for _ in range(n_epochs):
        dist = model.policy.get_distribution(obs)
        ratio = th.exp(dist.log_prob(actions) - ref_logp)
        surrogate = th.min(ratio * adv, th.clamp(ratio, 1 - eps, 1 + eps) * adv)
        loss = -(factor * weight * surrogate).mean() - model.ent_coef * dist.entropy().mean()
        model.policy.optimizer.zero_grad()
        loss.backward()
        model.policy.optimizer.step()
    return model


def actor_params(model):
    return {k: v for k, v in model.policy.state_dict().items() if "value" not in k}


def assert_same_actor(a, b, atol=1e-6):
    pa, pb = actor_params(a), actor_params(b)
    for key in pa:
        th.testing.assert_close(pa[key], pb[key], rtol=0, atol=atol, msg=key)


def digest(*modules_or_dicts):
    h = hashlib.sha256()
    for item in modules_or_dicts:
        state = item.state_dict() if hasattr(item, "state_dict") else item
        h.update(repr(state).encode())
    return h.hexdigest()


@pytest.mark.parametrize("n_epochs", [1, 4])
def test_mappo_on_policy_is_the_standard_clipped_objective(n_epochs):
    models = make_models(n_epochs=n_epochs, learning_rate=3e-2)
    batch = make_batch(models)
    critic = make_critic()
    adv = normalized_advantages(critic, batch)
    expected = {}
    for agent, model in models.items():
        obs, actions, mu = flat(batch.agents[agent], model)
        expected[agent] = reference_step(model, obs, actions, mu, adv, 1.0, 1.0, n_epochs)
    new, stats = update_in_place(models, critic, batch, UpdateConfig("mappo"), np.random.default_rng(0))
    assert new["agent_0"] is models["agent_0"]
    for agent in models:
        assert_same_actor(new[agent], expected[agent], atol=2e-6)
        assert stats.agents[agent]["weight_mean"] == 1.0 and stats.agents[agent]["factor_max"] == 1.0
    if n_epochs > 1:
        assert max(s["clip_fraction"] for s in stats.agents.values()) > 0  # clipping was exercised
    assert stats.rho["mean"] == pytest.approx(1.0, abs=1e-6)


def test_single_agent_happo_equals_sb3_ppo_train():
    models = make_models(n_agents=1, n_epochs=4, learning_rate=3e-2)
    ours = models["agent_0"]
    theirs = copy.deepcopy(ours)
    batch = make_batch(models)
    critic = make_critic()
    _, adv = gae(
        batch.reward,
        critic.predict(batch.state),
        critic.predict(batch.next_state),
        batch.terminated,
        batch.truncated,
        0.99,
        0.95,
    )
    part = batch.agents["agent_0"]
    buffer = RolloutBuffer(T, theirs.observation_space, theirs.action_space, device="cpu", n_envs=N_ENVS)
    buffer.observations[:] = part.obs
    buffer.actions[:] = part.actions
    buffer.log_probs[:] = part.log_prob
    buffer.advantages[:] = adv
    buffer.returns[:] = adv
    buffer.full, buffer.pos = True, T
    theirs.rollout_buffer = buffer
    theirs.set_logger(Logger(None, []))
    theirs.train()
    update_in_place(models, critic, batch, UpdateConfig("happo"), np.random.default_rng(0))
    assert_same_actor(ours, theirs, atol=1e-5)


@pytest.mark.parametrize("clip_around", ["start", "behaviour"])
@pytest.mark.parametrize("factor_clip", [None, 1.05])
def test_happo_factor_is_product_of_preceding_updated_ratios(clip_around, factor_clip):
    models = make_models(n_agents=3, learning_rate=5e-2)
    batch = make_batch(models, behaviour_noise=0.3)  # mu differs from the start policy
    critic = make_critic()
    start = {agent: copy.deepcopy(model) for agent, model in models.items()}
    log_rho = sum(log_prob(m, *flat(batch.agents[a], m)[:2]) - flat(batch.agents[a], m)[2] for a, m in models.items())
    adv = normalized_advantages(critic, batch, log_rho)
    cfg = UpdateConfig("happo", fixed_order=True, clip_around=clip_around, is_clip=1.2, factor_clip=factor_clip)
    _, stats = update_in_place(models, critic, batch, cfg, np.random.default_rng(0))
    assert stats.order == ["agent_0", "agent_1", "agent_2"]
    log_factor = th.zeros(T * N_ENVS)
    for agent in stats.order:
        obs, actions, mu = flat(batch.agents[agent], models[agent])
        start_logp = log_prob(start[agent], obs, actions)
        factor = th.exp(log_factor)
        if factor_clip is not None:
            factor = factor.clamp(1 / factor_clip, factor_clip)
        assert stats.agents[agent]["factor_mean"] == pytest.approx(factor.mean().item(), rel=1e-5)
        assert stats.agents[agent]["factor_max"] == pytest.approx(factor.max().item(), rel=1e-5)
        if clip_around == "start":
            ref, weight = start_logp, th.exp(start_logp - mu).clamp(max=1.2)
        else:
            ref, weight = mu, th.ones_like(mu)
        assert stats.agents[agent]["weight_mean"] == pytest.approx(weight.mean().item(), rel=1e-5)
        expected = reference_step(start[agent], obs, actions, ref, adv, weight, factor)
        assert_same_actor(models[agent], expected, atol=2e-6)
        log_factor += log_prob(models[agent], obs, actions) - mu  # the updated agent against mu
    assert stats.agents["agent_0"]["factor_max"] == 1.0
    assert stats.agents["agent_2"]["factor_max"] != 1.0


def test_happo_draws_a_fresh_order_and_mappo_keeps_agents_order():
    models = make_models(n_agents=3)
    batch, critic = make_batch(models), make_critic()
    rng = np.random.default_rng(0)
    orders = {tuple(update_in_place(models, critic, batch, UpdateConfig("happo"), rng)[1].order) for _ in range(6)}
    assert len(orders) > 1
    assert update_in_place(models, critic, batch, UpdateConfig("mappo"), rng)[1].order == [
        "agent_0",
        "agent_1",
        "agent_2",
    ]


def test_per_agent_hyperparameters_are_honoured():
    models = make_models(n_agents=2)
    a0, a1 = models["agent_0"], models["agent_1"]
    a0.n_epochs, a0.batch_size = 2, 8  # 4 minibatches x 2 epochs
    a1.n_epochs, a1.batch_size = 3, T * N_ENVS  # 1 minibatch x 3 epochs
    a0.lr_schedule = lambda progress: 1e-3 * progress
    a1.clip_range = lambda progress: 0.1 * progress
    for model in models.values():
        model._current_progress_remaining = 0.25
    _, stats = update_in_place(
        models, make_critic(), make_batch(models), UpdateConfig("mappo"), np.random.default_rng(0)
    )
    steps = {a: {int(s["step"]) for s in m.policy.optimizer.state.values()} for a, m in models.items()}
    assert steps == {"agent_0": {8}, "agent_1": {3}}
    assert stats.agents["agent_0"]["learning_rate"] == pytest.approx(2.5e-4)
    assert a0.policy.optimizer.param_groups[0]["lr"] == pytest.approx(2.5e-4)
    assert stats.agents["agent_1"]["clip_range"] == pytest.approx(0.025)


def test_zero_learning_rate_agent_does_not_move():
    models = make_models(n_agents=2)
    models["agent_1"].lr_schedule = lambda _: 0.0
    before = copy.deepcopy(actor_params(models["agent_1"]))
    update_in_place(models, make_critic(), make_batch(models), UpdateConfig("happo"), np.random.default_rng(0))
    for key, value in before.items():
        assert th.equal(value, actor_params(models["agent_1"])[key])


def test_throwaway_copy_leaves_real_actors_and_critic_untouched():
    """The lookahead pattern: psi on clones with a frozen critic changes nothing real."""
    models = make_models(n_agents=2)
    batch, critic = make_batch(models), make_critic()
    real = digest(
        *(m.policy for m in models.values()),
        *(m.policy.optimizer for m in models.values()),
        critic,
        critic.optimizer,
    )
    clones = clone_models(models)
    new, _ = update_in_place(clones, critic, batch, UpdateConfig("happo"), np.random.default_rng(0), train_critic=False)
    assert (
        digest(
            *(m.policy for m in models.values()),
            *(m.policy.optimizer for m in models.values()),
            critic,
            critic.optimizer,
        )
        == real
    )
    assert digest(new["agent_0"].policy) != digest(models["agent_0"].policy)


def test_discrete_actions_and_ippo_value_heads():
    models = make_models(n_agents=2, discrete=True, vf_coef=0.5)
    batch = make_batch(models)
    assert batch.agents["agent_0"].actions.dtype == np.int64
    value_before = copy.deepcopy(models["agent_0"].policy.value_net.state_dict())
    with pytest.raises(ValueError, match="algo='ippo' needs no critic"):
        update_in_place(models, make_critic(), batch, UpdateConfig("ippo"), np.random.default_rng(0))
    _, stats = update_in_place(models, None, batch, UpdateConfig("ippo"), np.random.default_rng(0))
    assert not th.equal(value_before["weight"], models["agent_0"].policy.value_net.weight)
    assert np.isfinite(stats.critic["loss"]) and "value_loss" in stats.agents["agent_1"]
    with pytest.raises(ValueError, match="algo='mappo' needs a critic"):
        update_in_place(models, None, batch, UpdateConfig("mappo"), np.random.default_rng(0))


def test_non_finite_loss_names_the_agent():
    models = make_models(n_agents=2)
    batch = make_batch(models)
    batch.reward[0, 0] = np.nan
    with pytest.raises(NonFiniteError, match="agent_0: the actor loss is nan") as info:
        update_in_place(models, make_critic(), batch, UpdateConfig("happo", fixed_order=True), np.random.default_rng(0))
    assert info.value.agent == "agent_0"


def test_update_config_rejects_bad_values():
    with pytest.raises(ValueError, match="algo='ppo' is not allowed"):
        UpdateConfig("ppo")
    with pytest.raises(ValueError, match="clip_around='mu' is not allowed"):
        UpdateConfig(clip_around="mu")
    with pytest.raises(ValueError, match="gae_lambda=1.5"):
        UpdateConfig(gae_lambda=1.5)
    with pytest.raises(ValueError, match="is_clip=0"):
        UpdateConfig(is_clip=0)
    with pytest.raises(ValueError, match="factor_clip=0.5"):
        UpdateConfig(factor_clip=0.5)


def test_off_policy_options_run_and_report_rho():
    models = make_models(n_agents=2)
    batch = make_batch(models, behaviour_noise=0.5)
    cfg = UpdateConfig("mappo", advantage="lambda", rho_bar=2.0, c_bar=0.5, is_clip=3.0)
    _, stats = update_in_place(models, make_critic(), batch, cfg, np.random.default_rng(0))
    assert stats.rho["max"] > 2.0 and 0 < stats.rho["truncated_fraction"] < 1
    assert 1.0 < stats.agents["agent_0"]["weight_max"] <= 3.0
    _, exact = update_in_place(
        make_models(n_agents=2), make_critic(), batch, UpdateConfig("mappo"), np.random.default_rng(0)
    )
    assert exact.agents["agent_0"]["weight_max"] > 2.0  # is_clip=None keeps the exact ratio start_i / mu_i


def test_ippo_without_critic_training_leaves_value_heads_alone():
    models = make_models(n_agents=2, discrete=True)
    before = copy.deepcopy(models["agent_1"].policy.value_net.state_dict())
    rng = np.random.default_rng(0)
    _, stats = update_in_place(models, None, make_batch(models), UpdateConfig("ippo"), rng, train_critic=False)
    assert th.equal(before["weight"], models["agent_1"].policy.value_net.weight) and stats.critic == {}


def test_actions_the_start_policy_almost_never_takes_give_a_finite_update():
    """mu samples some actions ~100 std away from pi^k (log start_i - log mu_i ~ -1e4): w_i underflows
    to 0 and, once pi_i has moved, r_i = pi_i / start_i overflows; w_i r_i must stay finite (0)."""
    models = make_models(n_agents=2, n_epochs=4, batch_size=8, ent_coef=1.0)  # the entropy term widens pi_i
    batch = make_batch(models)
    part = batch.agents["agent_0"]
    part.actions[:, :2] += 100.0  # mu's own log-probs of these actions are kept (mu is centred there)
    obs, actions, _ = flat(part, models["agent_0"])
    start_logp = log_prob(models["agent_0"], obs, actions).reshape(T, N_ENVS)
    assert (start_logp[:, :2] < -1000).all() and (start_logp[:, 2:] > -10).all()
    config = UpdateConfig("happo", fixed_order=True)
    _, stats = update_in_place(models, make_critic(), batch, config, np.random.default_rng(0))
    new_logp = log_prob(models["agent_0"], obs, actions).reshape(T, N_ENVS)
    assert (new_logp - start_logp)[:, :2].max() > 88  # r_i = exp(.) is inf in float32 on those rows
    assert np.isfinite(stats.agents["agent_0"]["policy_loss"]) and stats.agents["agent_0"]["weight_mean"] < 1
    assert all(th.isfinite(p).all() for model in models.values() for p in model.policy.parameters())
