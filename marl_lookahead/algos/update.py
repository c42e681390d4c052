"""The update operator psi(mu, pi^k): one trust-region round from the start policies pi^k on data of mu.

Plain IPPO / MAPPO / HAPPO is ``psi(pi^k, pi^k)``; the lookahead calls the same function twice. For each
agent i, in the update order:

    r_i   = pi_i(a_i|o_i) / start_i(a_i|o_i)             ratio inside the trust region around pi^k
    w_i   = start_i(a_i|o_i) / mu_i(a_i|o_i)             behaviour correction (1 when mu = start),
                                                         optionally truncated at is_clip
    M     = prod_{j updated before i} new_j(a_j|o_j) / mu_j(a_j|o_j)   HAPPO factor (1 for MAPPO / IPPO)
    L_i   = -mean(M w_i min(r_i A, clip(r_i, 1 - eps, 1 + eps) A)) - c_ent H(pi_i)

with A the V-trace advantage of pi^k (GAE when mu = start), computed once for the batch from the joint
ratio rho = prod_i start_i / mu_i. Together ``w_i r_i = pi_i / mu_i``: each agent's own action is
reweighted from mu to pi_i while its teammates' actions stay mu's, the paper's J(pi, mu) (eq. 11).
``clip_around="behaviour"`` instead uses r_i = pi_i / mu_i and w_i = 1.
r_i is capped at exp(MAX_LOG_RATIO) (pi_i / start_i = e^50, far outside any trust region): otherwise, on an
action mu samples that start_i almost never would (log start_i - log mu_i < -104, e.g. -1400), w_i
underflows to 0, r_i overflows to inf and w_i r_i A is NaN (and so is exp's gradient in the clipped term).
The cap changes nothing where A > 0 (the clipped term is taken) and, where A < 0, only drops the gradient
of rows beyond the cap.
The centralized critic (MAPPO / HAPPO) is then fitted on the V-trace targets; IPPO trains each agent's own
SB3 value head on its local observations.
With an agent's ``normalize_advantage``, A is normalized once over the whole batch (its valid rows),
HARL's and MAPPO's practice, not per minibatch as SB3's ``PPO.train`` does: a deliberate choice, so that
every minibatch of every agent weighs the same advantage of a row the same (per-minibatch statistics
of 100 rows are noisy and would rescale the trust-region step from minibatch to minibatch).
Epoch e of every network of one psi call (each actor, the critic) visits the rows in the same shuffled
order (:class:`EpochShuffles`). On envs with action masks every probability above (pi_i,
start_i and, at sampling time, mu_i) is the masked one, under the mask stored with the step
(``AgentBatch.action_mask``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from stable_baselines3.common.utils import explained_variance, update_learning_rate

from marl_lookahead.algos.action_bounds import mean_bound_penalty
from marl_lookahead.algos.actor_loss import (
    ACTOR_STATS,
    AgentSamples,
    clipped_surrogate,
    gaussian_actor_mlp,
    gaussian_loss_and_grads,
    normalized_advantages,
)
from marl_lookahead.algos.critic import CentralCritic
from marl_lookahead.algos.policies import Agent, evaluate_actions, log_prob_and_entropy
from marl_lookahead.algos.returns import vtrace
from marl_lookahead.algos.rollout import RolloutBatch, flatten
from marl_lookahead.algos.stacked_update import stackable_groups, train_stacked_actors
from marl_lookahead.algos.update_config import ALGOS as ALGOS  # re-exported: psi's settings live there
from marl_lookahead.algos.update_config import CLIP_AROUND as CLIP_AROUND
from marl_lookahead.algos.update_config import OffPolicyConfig as OffPolicyConfig
from marl_lookahead.algos.update_config import UpdateConfig
from marl_lookahead.algos.utils import EpochShuffles, NonFiniteError, check_finite


@dataclass
class UpdateStats:
    """What one psi call did: per-agent actor stats, critic stats, the order and the joint ratio."""

    agents: dict[str, dict[str, float]] = field(default_factory=dict)
    critic: dict[str, float] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)
    rho: dict[str, float] = field(default_factory=dict)


def update_in_place(
    start_policies: Mapping[str, Agent],
    critic: CentralCritic | None,
    batch: RolloutBatch,
    config: UpdateConfig,
    rng: np.random.Generator,
    train_critic: bool = True,
    order: Sequence[str] | None = None,
) -> tuple[dict[str, Agent], UpdateStats]:
    """psi(mu, pi^k): update ``start_policies`` (pi^k, changed in place) on ``batch`` sampled by mu.

    mu enters only through ``batch.agents[i].log_prob``. Each agent's SB3 hyperparameters are honoured
    (``learning_rate`` and ``clip_range`` schedules at the model's ``_current_progress_remaining``,
    ``ent_coef``, ``n_epochs``, ``batch_size``, ``max_grad_norm``, ``target_kl``; for IPPO also
    ``vf_coef`` and ``clip_range_vf``); ``normalize_advantage`` normalizes over the batch, not per
    minibatch (see the module docstring). Steps with ``batch.valid`` False get advantage 0
    and are left out of the actor and critic losses, advantage normalization and explained variance.

    :param critic: the centralized critic (MAPPO / HAPPO); None for IPPO.
    :param rng: draws the HAPPO order and each epoch's row order (shared by the actors and the critic).
    :param train_critic: fit the critic (IPPO: the value heads) on the V-trace targets.
    :param order: HAPPO's update order (a permutation of the agents), e.g. one drawn once per iteration
        and shared by the lookahead and the real pass; None: ``config.fixed_order`` or a fresh random
        permutation from ``rng``. Only HAPPO has an order (an error otherwise).
    :return: ``(new_policies, stats)``; ``new_policies`` are the ``start_policies`` objects, updated.
    """
    agents = list(start_policies)
    _check_inputs(start_policies, critic, batch, config, order)
    data, mu_logp, start_logp, log_rho = _batch_log_probs(start_policies, batch)
    # V-trace of pi^k from data of mu, with the joint ratio rho = prod_i start_i / mu_i
    values, estimates = _value_estimates(start_policies, critic, batch, log_rho, config)
    rho = np.exp(log_rho)
    stats = UpdateStats(rho={"mean": float(rho.mean()), "max": float(rho.max())})
    stats.rho["truncated_fraction"] = float(np.mean(rho > config.rho_bar))

    keep = th.as_tensor(flatten(batch.valid))

    def rows(x: th.Tensor) -> th.Tensor:
        return x[keep.to(x.device)]

    if order is None:
        order = update_order(agents, config, rng)
    stats.order = list(order)
    shuffles = EpochShuffles(rng)
    factor = th.ones(batch.size, dtype=th.float64)  # M: prod over agents updated so far of new_j / mu_j

    def actor_rows(agent: str) -> tuple[AgentSamples, th.Tensor, th.Tensor]:
        """The agent's training rows at the current factor, with M and w_i over the whole batch."""
        model = start_policies[agent]
        obs, actions, logp_mu, mask = data[agent]
        if config.clip_around == "start":  # r_i = pi_i / start_i,  w_i = start_i / mu_i (<= is_clip)
            ref_logp = start_logp[agent]
            weight = th.exp(start_logp[agent] - logp_mu)
            if config.is_clip is not None:
                weight = weight.clamp(max=config.is_clip)
        else:  # r_i = pi_i / mu_i,  w_i = 1
            ref_logp, weight = logp_mu, th.ones_like(logp_mu)
        m = factor if config.factor_clip is None else factor.clamp(1 / config.factor_clip, config.factor_clip)
        targets, advantages = estimates[agent]
        samples = AgentSamples(
            rows(obs), rows(actions), rows(ref_logp), rows(weight), rows(m.to(ref_logp)),
            rows(_flat(advantages, model)), None if mask is None else rows(mask),
        )  # fmt: skip
        if config.algo == "ippo" and train_critic:  # the agent's own value head, alongside the actor
            samples = replace(
                samples, value_targets=rows(_flat(targets, model)), old_values=rows(_flat(values[agent], model))
            )
        return samples, m, weight

    # MAPPO's agents are independent (M = 1): same-shaped ones train as one stacked network
    groups = stackable_groups(start_policies) if config.algo == "mappo" and config.stack_agents else []
    stacked: dict[str, dict[str, float]] = {}  # the stats of the agents trained in a stack
    for agent in order:
        model = start_policies[agent]
        obs, actions, logp_mu, mask = data[agent]
        samples, m, weight = actor_rows(agent)
        group = next((group for group in groups if agent in group), None)
        if group is None:
            stats.agents[agent] = _train_actor(agent, model, samples, shuffles, config.mean_bound_coef)
        else:
            if agent not in stacked:
                rows_of = {a: samples if a == agent else actor_rows(a)[0] for a in group}
                group_models = {a: start_policies[a] for a in group}
                stacked.update(train_stacked_actors(group_models, rows_of, shuffles, config.mean_bound_coef))
            stats.agents[agent] = stacked[agent]
        new_logp = _log_prob(model, obs, actions, mask)
        d = (new_logp - start_logp[agent]).double()
        stats.agents[agent].update(
            approx_kl=float(((th.exp(d) - 1) - d).mean()),  # KL(start || new), estimated on the batch
            factor_mean=float(m.mean()),
            factor_max=float(m.max()),
            weight_mean=float(weight.mean()),
            weight_max=float(weight.max()),
        )
        if config.algo == "happo":
            factor = factor * th.exp(new_logp - logp_mu).double().cpu()

    if train_critic:
        stats.critic = _fit_values(critic, batch, values, estimates, stats, config, shuffles)
    return dict(start_policies), stats


def update_order(agents: Sequence[str], config: UpdateConfig, rng: np.random.Generator) -> list[str]:
    """The order psi updates ``agents`` in: a random permutation from ``rng`` for HAPPO (its
    ``possible_agents`` order with ``fixed_order``); MAPPO / IPPO update all at once (listed as given)."""
    if config.algo == "happo" and not config.fixed_order:
        return [agents[i] for i in rng.permutation(len(agents))]
    return list(agents)


def fit_critic(
    start_policies: Mapping[str, Agent],
    critic: CentralCritic,
    batch: RolloutBatch,
    config: UpdateConfig,
    rng: np.random.Generator,
) -> dict[str, float]:
    """Fit the centralized ``critic`` alone on ``batch``'s V-trace targets of ``start_policies`` (the
    critic part of psi, e.g. a lookahead copy of the critic fitted on twin data); returns its stats."""
    if config.algo == "ippo":
        raise ValueError("fit_critic needs a centralized critic; algo='ippo' trains the agents' value heads")
    _check_inputs(start_policies, critic, batch, config, None)
    log_rho = _batch_log_probs(start_policies, batch)[3]
    values, estimates = _value_estimates(start_policies, critic, batch, log_rho, config)
    return _fit_values(critic, batch, values, estimates, UpdateStats(), config, EpochShuffles(rng))


def _batch_log_probs(start_policies: Mapping[str, Agent], batch: RolloutBatch) -> tuple[dict, dict, dict, np.ndarray]:
    """Per agent: the flat tensors of :func:`_agent_tensors`, mu's and pi^k's log-probs of the batch
    actions; and the ``(T, n)`` log joint ratio log prod_i start_i / mu_i."""
    agents = list(start_policies)
    data = {agent: _agent_tensors(start_policies[agent], batch, agent) for agent in agents}
    mu_logp = {agent: data[agent][2] for agent in agents}
    start_logp = {
        agent: _log_prob(start_policies[agent], data[agent][0], data[agent][1], data[agent][3]) for agent in agents
    }
    log_rho = sum((start_logp[a] - mu_logp[a]).double().cpu().numpy() for a in agents)
    return data, mu_logp, start_logp, log_rho.reshape(batch.reward.shape)


def _check_inputs(
    start_policies: Mapping[str, Agent],
    critic: CentralCritic | None,
    batch: RolloutBatch,
    config: UpdateConfig,
    order: Sequence[str] | None,
) -> None:
    if order is not None and (config.algo != "happo" or sorted(order) != sorted(start_policies)):
        raise ValueError(
            f"order={list(order)!r} is not allowed: it must be a permutation of {sorted(start_policies)} "
            f"and only HAPPO has an update order (algo={config.algo!r})"
        )
    if (critic is None) != (config.algo == "ippo"):
        raise ValueError(f"algo={config.algo!r} needs {'no critic' if config.algo == 'ippo' else 'a critic'}")
    if set(batch.agents) != set(start_policies):
        raise ValueError(f"batch agents {sorted(batch.agents)} differ from the policies' {sorted(start_policies)}")
    for agent, part in batch.agents.items():
        maskable = isinstance(start_policies[agent], MaskablePPO)
        if maskable != (part.action_mask is not None):
            raise ValueError(
                f"{agent}: a {type(start_policies[agent]).__name__} model needs a batch "
                f"{'with' if maskable else 'without'} action masks (AgentBatch.action_mask), got "
                f"{'none' if part.action_mask is None else 'one'}"
            )
        if part.action_mask is not None:
            expected = (*batch.reward.shape, start_policies[agent].action_space.n)
            if part.action_mask.shape != expected:
                raise ValueError(
                    f"{agent}: action_mask must have shape {expected} (T, n, A), got {part.action_mask.shape}"
                )
    if not batch.valid.any():
        raise ValueError(
            f"all {batch.size} steps of the batch are marked invalid (every one was reset for non-finite "
            "env values); there is nothing to update on: check the env"
        )


def _value_estimates(
    start_policies: Mapping[str, Agent],
    critic: CentralCritic | None,
    batch: RolloutBatch,
    log_rho: np.ndarray,
    config: UpdateConfig,
) -> tuple[dict[str, np.ndarray], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Per agent: V(s_t) and the V-trace ``(targets, advantages)``, all ``(T, n)``.

    MAPPO / HAPPO: one centralized V(state) shared by every agent; IPPO: each agent's own SB3 value head
    on its local observations.
    """

    def vtrace_of(v: np.ndarray, next_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        data = (batch.reward, v, next_v, batch.terminated, batch.truncated, log_rho)
        settings = (config.gamma, config.gae_lambda, config.rho_bar, config.c_bar, config.advantage)
        return vtrace(*data, *settings, valid=batch.valid)

    if config.algo == "ippo":
        values = {a: _predict_values(m, batch.agents[a].obs) for a, m in start_policies.items()}
        return values, {
            a: vtrace_of(values[a], _predict_values(m, batch.agents[a].next_obs)) for a, m in start_policies.items()
        }
    v = critic.predict(batch.state)
    shared = vtrace_of(v, critic.predict(batch.next_state))
    return {a: v for a in start_policies}, {a: shared for a in start_policies}


def _fit_values(
    critic: CentralCritic | None,
    batch: RolloutBatch,
    values: dict[str, np.ndarray],
    estimates: dict[str, tuple[np.ndarray, np.ndarray]],
    stats: UpdateStats,
    config: UpdateConfig,
    shuffles: EpochShuffles,
) -> dict[str, float]:
    """Fit the centralized critic on the V-trace targets of the valid steps (IPPO: report what the
    value heads did)."""
    valid = flatten(batch.valid)
    if config.algo == "ippo":
        agents = list(values)
        predicted = np.concatenate([values[a].ravel()[valid] for a in agents])
        targets = np.concatenate([estimates[a][0].ravel()[valid] for a in agents])
        loss = np.mean([stats.agents[a]["value_loss"] for a in agents])
        return {"loss": float(loss), "explained_variance": float(explained_variance(predicted, targets))}
    targets = next(iter(estimates.values()))[0]
    v = next(iter(values.values()))  # V(s_t) before the fit, computed for the advantages
    result = critic.fit(flatten(batch.state)[valid], flatten(targets)[valid], shuffles, values=flatten(v)[valid])
    check_finite("critic", critic.parameters(), "parameters")
    return result


def _train_actor(
    agent: str, model: Agent, samples: AgentSamples, shuffles: EpochShuffles, mean_bound_coef: float = 0.0
) -> dict[str, float]:
    """Minibatch epochs of one agent's clipped surrogate (plus its value head when ``samples`` has
    value targets, IPPO; plus ``mean_bound_coef`` times the out-of-bounds mean penalty when positive);
    with masks, the distributions are masked by each step's stored action mask. SB3's stock Gaussian
    MLP actor (no masks, no value head in the loss) gets its gradient by hand
    (:func:`~marl_lookahead.algos.actor_loss.gaussian_loss_and_grads`), every other policy through autograd.

    The minibatch statistics are summed on the device and read once, after the last epoch; a non-finite
    loss stops the update at the end of its epoch. Only ``target_kl`` reads a number per minibatch (SB3's
    early stop, checked before the step)."""
    policy = model.policy
    policy.set_training_mode(True)
    progress = model._current_progress_remaining
    update_learning_rate(policy.optimizer, model.lr_schedule(progress))
    eps = model.clip_range(progress)
    eps_vf = model.clip_range_vf(progress) if model.clip_range_vf is not None else None
    advantages = samples.advantages
    if model.normalize_advantage and len(advantages) > 1:  # over the batch, see the module docstring
        samples = normalized_advantages(samples)
    parameters = list(policy.parameters())
    totals = th.zeros(len(ACTOR_STATS), device=advantages.device)  # ACTOR_STATS summed over minibatches
    value_loss = th.zeros((), device=advantages.device)
    # SB3's stock Gaussian actor: the loss's gradient by hand (actor_loss.py), else autograd
    by_hand = gaussian_actor_mlp(model) if samples.value_targets is None and samples.mask is None else None
    policy.optimizer.zero_grad()
    steps, stop = 0, False
    for epoch in range(model.n_epochs):
        for rows in samples.minibatches(model.batch_size, shuffles.order(len(samples), epoch, advantages.device)):
            if by_hand is not None:
                loss, policy_loss, entropy, ratio, log_ratio = gaussian_loss_and_grads(
                    by_hand, model, rows, eps, mean_bound_coef
                )
            else:
                loss, policy_loss, entropy, ratio, log_ratio, value_loss = _actor_loss(
                    model, rows, eps, eps_vf, mean_bound_coef
                )
            with th.no_grad():
                clip_fraction = ((ratio - 1).abs() > eps).float().mean()
                totals += th.stack((loss, policy_loss, entropy, clip_fraction, value_loss))
            steps += 1
            if model.target_kl is not None:  # SB3's early stop, checked before the step
                with th.no_grad():
                    stop = ((ratio - 1) - log_ratio).mean().item() > 1.5 * model.target_kl
                if stop:
                    break
            if by_hand is None:
                policy.optimizer.zero_grad()
                loss.backward()
            th.nn.utils.clip_grad_norm_(parameters, model.max_grad_norm)
            policy.optimizer.step()
        if not th.isfinite(totals[0]):
            raise NonFiniteError(f"{agent}: the actor loss is {totals[0].item()} in epoch {epoch}", agent)
        if stop:
            break
    check_finite(agent, parameters, "policy parameters")
    policy.set_training_mode(False)
    means = dict(zip(ACTOR_STATS, (totals / steps).tolist()))
    stats = {name: means[name] for name in ("policy_loss", "entropy", "clip_fraction")}
    stats.update(learning_rate=float(model.lr_schedule(progress)), clip_range=float(eps))
    if samples.value_targets is not None:
        stats["value_loss"] = means["value_loss"]
    return stats


def _actor_loss(
    model: Agent, rows: AgentSamples, eps: float, eps_vf: float | None, mean_bound_coef: float
) -> tuple[th.Tensor, ...]:
    """``(loss, policy_loss, entropy, ratio, log_ratio, value_loss)`` of one minibatch on autograd's
    graph: any SB3 policy, masked distributions, IPPO's value head (``value_loss`` 0 without it)."""
    value_loss = th.zeros((), device=rows.advantages.device)
    if rows.value_targets is None:
        logp, entropy = log_prob_and_entropy(model, rows.obs, rows.actions, rows.mask)
    else:
        values, logp, entropy = evaluate_actions(model, rows.obs, rows.actions, rows.mask)
        entropy = entropy.mean() if entropy is not None else -logp.mean()
    policy_loss, ratio, log_ratio = clipped_surrogate(logp, rows, eps)
    loss = policy_loss - model.ent_coef * entropy
    if mean_bound_coef > 0:
        loss = loss + mean_bound_coef * mean_bound_penalty(model, rows.obs)
    if rows.value_targets is not None:
        target, old = rows.value_targets, rows.old_values
        values = values.flatten()
        if eps_vf is not None:
            values = old + th.clamp(values - old, -eps_vf, eps_vf)
        value_loss = th.nn.functional.mse_loss(target, values)
        loss = loss + model.vf_coef * value_loss
    return loss, policy_loss, entropy, ratio, log_ratio, value_loss


def _agent_tensors(
    model: Agent, batch: RolloutBatch, agent: str
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor | None]:
    """Flat ``(N, ...)`` tensors of one agent's observations, actions, behaviour log-probs and action
    masks (``(N, A)`` bool, None on unmasked envs)."""
    part, device = batch.agents[agent], model.policy.device
    obs = th.as_tensor(flatten(part.obs), device=device)
    actions = th.as_tensor(flatten(part.actions), device=device)
    if isinstance(model.action_space, spaces.Discrete):
        actions = actions.long()
    logp = th.as_tensor(flatten(part.log_prob), device=device, dtype=th.float32)
    mask = None
    if part.action_mask is not None:
        mask = th.as_tensor(flatten(part.action_mask), device=device, dtype=th.bool)
    return obs, actions, logp, mask


@th.no_grad()
def _log_prob(model: Agent, obs: th.Tensor, actions: th.Tensor, mask: th.Tensor | None) -> th.Tensor:
    return log_prob_and_entropy(model, obs, actions, mask)[0]


@th.no_grad()
def _predict_values(model: Agent, obs: np.ndarray) -> np.ndarray:
    """The agent's own SB3 value head on ``(T, n, *obs_shape)`` -> ``(T, n)`` float64."""
    flat = th.as_tensor(flatten(obs), device=model.policy.device)
    return model.policy.predict_values(flat).double().cpu().numpy().reshape(obs.shape[:2])


def _flat(array: np.ndarray, model: Agent) -> th.Tensor:
    return th.as_tensor(flatten(array), dtype=th.float32, device=model.policy.device)
