"""MAPPO's actor update for agents with one network shape: the agents as one stacked network.

MAPPO's agents train independently (HAPPO's factor M is 1), every one on the same rows in the same
order (:class:`~marl_lookahead.algos.utils.EpochShuffles`). For a group of agents whose SB3 Gaussian
``MlpPolicy`` actors have the same shapes and PPO settings, the update therefore runs all of them at once:

- the actors' weights are stacked into ``(A, ...)`` tensors and the MLP runs as one ``baddbmm`` per
  layer on ``(A, n, features)`` (:func:`~marl_lookahead.algos.batched.stacked_forward`);
- the loss is ``sum_i L_i`` (each L_i the per-agent clipped surrogate minus ``ent_coef`` times the
  entropy, :mod:`~marl_lookahead.algos.actor_loss`): the agents share no parameter, so its gradient
  in agent i's slice is grad L_i;
- each agent's gradient is clipped to its own ``max_grad_norm`` (``torch.nn.utils.clip_grad_norm_`` per
  slice) and one Adam steps the stacks; Adam works element by element, so this is each agent's own
  Adam step (the agents' optimizer states are stacked in and copied back).

Each agent's SB3 policy stays the source of truth: its parameters and its optimizer's state are read at
the start and written back at the end, so saved zips and resumed runs are ordinary SB3 models. The result
equals one agent after another up to float rounding (a batched matmul rounds differently from SB3's
``nn.Linear``), not bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch as th
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.utils import update_learning_rate

from marl_lookahead.algos.action_bounds import bound_penalty
from marl_lookahead.algos.actor_loss import (
    ACTOR_STATS,
    AgentSamples,
    clipped_surrogate,
    gaussian_surrogate_grads,
    normalized_advantages,
)
from marl_lookahead.algos.batched import actor_layers, layer_signature, stack_layers, stacked_forward
from marl_lookahead.algos.mlp_grad import Mlp
from marl_lookahead.algos.policies import Agent, gaussian_log_prob_and_entropy
from marl_lookahead.algos.utils import EpochShuffles, NonFiniteError, check_finite

MAX_GRAD_NORM_EPS = 1e-6  # torch.nn.utils.clip_grad_norm_'s: coefficient max_norm / (norm + 1e-6)


def stackable_groups(models: Mapping[str, Agent]) -> list[list[str]]:
    """The groups (two or more agents, in ``models`` order) that :func:`train_stacked_actors` can train
    together: SB3 Gaussian ``MlpPolicy`` actors with the same layer shapes, the same ``n_epochs``,
    ``batch_size``, ``ent_coef``, ``max_grad_norm``, ``normalize_advantage``, learning rate and clip
    range at their current progress, no ``target_kl`` (its early stop is per agent), and the same
    ``torch.optim.Adam`` settings and step count. Every other agent trains alone."""
    by_key: dict[tuple, list[str]] = {}
    for agent, model in models.items():
        key = _stack_key(model)
        if key is not None:
            by_key.setdefault(key, []).append(agent)
    return [group for group in by_key.values() if len(group) > 1]


def train_stacked_actors(
    models: Mapping[str, Agent],
    samples: Mapping[str, AgentSamples],
    shuffles: EpochShuffles,
    mean_bound_coef: float = 0.0,
) -> dict[str, dict[str, float]]:
    """Minibatch epochs of the clipped surrogate of every agent of one :func:`stackable_groups` group as
    one stacked network; ``samples``: each agent's rows (the same number N for all, no masks or value
    targets). Updates the agents' policies and optimizer states in place.

    :param mean_bound_coef: weight of the out-of-bounds mean penalty (0: none), as in the per-agent update.
    :return: per agent, the per-agent update's stats (``policy_loss``, ``entropy``, ``clip_fraction``,
        ``learning_rate``, ``clip_range``).
    """
    agents = list(models)
    first = models[agents[0]]
    progress = first._current_progress_remaining
    learning_rate, eps = float(first.lr_schedule(progress)), float(first.clip_range(progress))
    for agent in agents:  # the agents' own optimizers carry the scheduled rate, as after a per-agent update
        update_learning_rate(models[agent].policy.optimizer, learning_rate)
    own = [_actor_parameters(models[agent]) for agent in agents]  # per agent, in the order of `stacked`
    layers = stack_layers([actor_layers(models[agent].policy) for agent in agents])
    log_std = th.stack([models[agent].policy.log_std.detach() for agent in agents])  # (A, D)
    stacked = [p for layer in layers if isinstance(layer, tuple) for p in layer] + [log_std]
    by_hand = Mlp.of(layers)  # ReLU / Tanh: the gradients by hand (actor_loss.py), else autograd
    for p in stacked:
        p.requires_grad_(True)
    optimizer = _stacked_adam([models[agent].policy.optimizer for agent in agents], own, stacked, learning_rate)
    columns = {name: th.stack([getattr(samples[agent], name) for agent in agents]) for name in _COLUMNS}
    rows = AgentSamples(**{**columns, "obs": columns["obs"].float()})  # (A, N, ...)
    if first.normalize_advantage and len(rows) > 1:  # over the batch, as in the per-agent update
        rows = normalized_advantages(rows)
    boxes = [models[agent].action_space for agent in agents]
    low, high = (np.stack([getattr(box, bound).reshape(1, -1) for box in boxes]) for bound in ("low", "high"))
    device = log_std.device
    totals = th.zeros(len(agents), len(ACTOR_STATS), device=device)  # ACTOR_STATS summed over minibatches
    no_value_loss = th.zeros(len(agents), device=device)
    steps = 0
    for epoch in range(first.n_epochs):
        for minibatch in rows.minibatches(first.batch_size, shuffles.order(len(rows), epoch, device)):
            if by_hand is not None:
                mean, inputs = by_hand.forward(minibatch.obs)  # (A, n, D)
                terms, (d_mean, d_log_std) = gaussian_surrogate_grads(
                    mean, log_std[:, None, :], minibatch, eps, first.ent_coef, mean_bound_coef, low, high
                )
                by_hand.backward(inputs, d_mean)
                log_std.grad = d_log_std.reshape(log_std.shape)
                loss, policy_loss, entropy, ratio, _ = terms
            else:
                mean = stacked_forward(layers, minibatch.obs)  # (A, n, D)
                logp, entropy = gaussian_log_prob_and_entropy(mean, log_std[:, None, :], minibatch.actions)
                entropy = entropy[:, 0]
                policy_loss, ratio, _ = clipped_surrogate(logp, minibatch, eps)
                loss = policy_loss - first.ent_coef * entropy  # (A,)
                if mean_bound_coef > 0:
                    loss = loss + mean_bound_coef * bound_penalty(mean, low, high)
            with th.no_grad():
                clip_fraction = ((ratio - 1).abs() > eps).float().mean(-1)
                totals += th.stack((loss, policy_loss, entropy, clip_fraction, no_value_loss), dim=1)
            steps += 1
            if by_hand is None:
                optimizer.zero_grad()
                loss.sum().backward()  # no shared parameters: agent i's slice gets grad L_i
            _clip_grad_norms(stacked, first.max_grad_norm)
            optimizer.step()
        finite = th.isfinite(totals[:, 0])
        if not finite.all():
            bad = int((~finite).nonzero()[0, 0])
            raise NonFiniteError(
                f"{agents[bad]}: the actor loss is {totals[bad, 0].item()} in epoch {epoch}", agents[bad]
            )
    _write_back(optimizer, stacked, own, [models[agent].policy.optimizer for agent in agents])
    for agent, parameters in zip(agents, own):
        check_finite(agent, parameters, "policy parameters")
    means = (totals / steps).tolist()
    stats = {}
    for agent, values in zip(agents, means):
        named = dict(zip(ACTOR_STATS, values))
        stats[agent] = {name: named[name] for name in ("policy_loss", "entropy", "clip_fraction")}
        stats[agent].update(learning_rate=learning_rate, clip_range=eps)
    return stats


_COLUMNS = ("obs", "actions", "ref_logp", "weight", "factor", "advantages")  # AgentSamples' first six fields


def _stack_key(model: Agent) -> tuple | None:
    """What must agree for agents to train as one stack (:func:`stackable_groups`); None: never stacked."""
    policy = model.policy
    layers = actor_layers(policy)
    if layers is None or type(policy.action_dist) is not DiagGaussianDistribution or model.target_kl is not None:
        return None
    optimizer = policy.optimizer
    if type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
        return None
    states = [optimizer.state.get(p, {}) for p in _actor_parameters(model)]
    steps = {float(state["step"]) if "step" in state else None for state in states}
    if len(steps) != 1:
        return None
    progress = model._current_progress_remaining
    settings = (model.n_epochs, model.batch_size, model.ent_coef, model.max_grad_norm, model.normalize_advantage)
    schedules = (float(model.lr_schedule(progress)), float(model.clip_range(progress)))
    adam = tuple(sorted((name, value) for name, value in optimizer.defaults.items() if name != "lr"))
    return layer_signature(policy, layers), settings, schedules, adam, steps.pop()


def _actor_parameters(model: Agent) -> list[th.nn.Parameter]:
    """The actor's parameters in stacking order: each linear layer's weight and bias, then ``log_std``."""
    linear = [layer for layer in actor_layers(model.policy) if isinstance(layer, th.nn.Linear)]
    return [p for layer in linear for p in (layer.weight, layer.bias)] + [model.policy.log_std]


def _stacked_adam(
    optimizers: list[th.optim.Adam], own: list[list[th.Tensor]], stacked: list[th.Tensor], learning_rate: float
) -> th.optim.Adam:
    """An Adam over the ``stacked`` tensors with the agents' settings and their states stacked in (the
    step count is the same for all, :func:`stackable_groups`)."""
    optimizer = th.optim.Adam(stacked, **{**optimizers[0].defaults, "lr": learning_rate})
    for position, tensor in enumerate(stacked):
        states = [opt.state.get(params[position], {}) for opt, params in zip(optimizers, own)]
        if not states[0]:
            continue  # no step taken yet
        optimizer.state[tensor] = {
            name: value.clone() if name == "step" else th.stack([s[name].reshape(tensor.shape[1:]) for s in states])
            for name, value in states[0].items()
        }
    return optimizer


@th.no_grad()
def _write_back(
    optimizer: th.optim.Adam, stacked: list[th.Tensor], own: list[list[th.Tensor]], optimizers: list[th.optim.Adam]
) -> None:
    """Copy each agent's slice of the stacked parameters and Adam state into its own policy and optimizer
    (new state entries in the agent optimizer's parameter order, as its own step would add them)."""
    for i, (params, agent_optimizer) in enumerate(zip(own, optimizers)):
        position_of = {id(parameter): position for position, parameter in enumerate(params)}
        for parameter in agent_optimizer.param_groups[0]["params"]:
            if id(parameter) not in position_of:
                continue  # the value net: MAPPO's actor loss gives it no gradient
            tensor = stacked[position_of[id(parameter)]]
            parameter.copy_(tensor[i].reshape(parameter.shape))
            agent_optimizer.state[parameter] = {
                name: value.clone() if name == "step" else value[i].reshape(parameter.shape).clone()
                for name, value in optimizer.state[tensor].items()
            }


def _clip_grad_norms(stacked: list[th.Tensor], max_norm: float) -> None:
    """Scale each agent's slice of the gradients to norm at most ``max_norm`` (its own
    ``clip_grad_norm_`` over all its actor parameters)."""
    grads = [p.grad for p in stacked if p.grad is not None]
    norms = th.linalg.vector_norm(th.stack([th.linalg.vector_norm(g.flatten(1), dim=1) for g in grads]), dim=0)
    coefficient = (max_norm / (norms + MAX_GRAD_NORM_EPS)).clamp(max=1.0)  # (A,)
    for g in grads:
        g.mul_(coefficient.view(-1, *([1] * (g.dim() - 1))))
