"""An actor's training rows and its clipped surrogate, shared by the per-agent update
(:mod:`~marl_lookahead.algos.update`) and MAPPO's stacked one (:mod:`~marl_lookahead.algos.stacked_update`).

    r   = exp(min(log pi(a|o) - ref_logp, MAX_LOG_RATIO))
    L   = -mean(M w min(r A, clip(r, 1 - eps, 1 + eps) A))

over the last dimension (rows), so one call serves one agent's ``(N,)`` rows or a stack of agents'
``(A, N)``; ``ref_logp``, ``w`` (weight), ``M`` (factor) and ``A`` are the :class:`AgentSamples` columns.

For SB3's stock Gaussian MLP actor, :func:`gaussian_loss_and_grads` gives the per-agent update's whole
loss ``L - c_ent H + c_b P`` (P the out-of-bounds mean penalty of
:mod:`~marl_lookahead.algos.action_bounds`) with its gradient written by hand. With
``log pi = sum_d -(a_d - m_d)^2 / (2 sigma_d^2) - log sigma_d - log sqrt(2 pi)`` and H = sum_d log sigma_d + const:

    dL/dlog pi_n      = -(M w)_n r_n A_n / N     where the unclipped term is the minimum and log r < 50, else 0
    dL/dm_nd          = dL/dlog pi_n (a_nd - m_nd) / sigma_d^2  +  c_b (m_nd - clip(m_nd, low_d, high_d)) / N
    dL/dlog sigma_d   = sum_n dL/dlog pi_n ((a_nd - m_nd)^2 / sigma_d^2 - 1)  -  c_ent

and dL/dm is backpropagated through the MLP by :class:`~marl_lookahead.algos.mlp_grad.Mlp`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.distributions import DiagGaussianDistribution

from marl_lookahead.algos.action_bounds import bound_penalty
from marl_lookahead.algos.batched import actor_layers
from marl_lookahead.algos.mlp_grad import Mlp
from marl_lookahead.algos.policies import Agent, gaussian_log_prob_and_entropy

MAX_LOG_RATIO = 50.0  # cap of log r before exp: w r = 0 * inf would be NaN (see update.py's docstring)
ACTOR_STATS = ("loss", "policy_loss", "entropy", "clip_fraction", "value_loss")  # summed over minibatches


@dataclass(frozen=True)
class AgentSamples:
    """One agent's training rows of psi: ``(N, ...)`` tensors over the batch's valid steps (a stack of
    agents: ``(A, N, ...)``, rows along dimension 1).

    :param obs: observations.
    :param actions: the sampled actions.
    :param ref_logp: the log-probs the ratio r_i is measured against (pi^k's; mu's with
        ``clip_around="behaviour"``).
    :param weight: the behaviour weight w_i.
    :param factor: HAPPO's factor M (1 for MAPPO / IPPO).
    :param advantages: the V-trace advantages.
    :param mask: ``(N, A)`` bool action masks (envs with masks), else None.
    :param value_targets: IPPO: the value head's V-trace targets (None: the value head is not trained).
    :param old_values: IPPO: its values before the update (for ``clip_range_vf``).
    """

    obs: th.Tensor
    actions: th.Tensor
    ref_logp: th.Tensor
    weight: th.Tensor
    factor: th.Tensor
    advantages: th.Tensor
    mask: th.Tensor | None = None
    value_targets: th.Tensor | None = None
    old_values: th.Tensor | None = None

    def __len__(self) -> int:
        """The number of rows N."""
        return self.advantages.shape[-1]

    def minibatches(self, batch_size: int, order: th.Tensor) -> Iterator[AgentSamples]:
        """The rows in ``order`` (a permutation of ``range(len(self))``) as consecutive minibatches of
        ``batch_size`` (the last may be smaller): one gather per column, then views of it."""
        dim = self.advantages.dim() - 1  # 0 for one agent, 1 for a stack
        shuffled = self._map(lambda column: column.index_select(dim, order) if dim else column[order])
        for start in range(0, len(self), batch_size):
            length = min(batch_size, len(self) - start)
            yield shuffled._map(lambda column, start=start, length=length: column.narrow(dim, start, length))

    def _map(self, fn: Any) -> AgentSamples:
        columns = {f.name: getattr(self, f.name) for f in fields(self)}
        return AgentSamples(**{name: None if column is None else fn(column) for name, column in columns.items()})


def normalized_advantages(samples: AgentSamples) -> AgentSamples:
    """``samples`` with each agent's advantages normalized over its rows, ``(A - mean) / (std + 1e-8)``."""
    advantages = samples.advantages
    mean, std = advantages.mean(-1, keepdim=True), advantages.std(-1, keepdim=True)
    return replace(samples, advantages=(advantages - mean) / (std + 1e-8))


def clipped_surrogate(logp: th.Tensor, rows: AgentSamples, eps: float) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """``(policy_loss, ratio, log_ratio)`` of the module docstring for log-probs ``logp`` (``(N,)`` or
    ``(A, N)``) of ``rows``' actions; ``policy_loss`` is averaged over the rows (a scalar, or ``(A,)``)."""
    return _surrogate_terms(logp, rows, eps)[:3]


def _surrogate_terms(logp: th.Tensor, rows: AgentSamples, eps: float) -> tuple[th.Tensor, ...]:
    """:func:`clipped_surrogate`'s three values, then the row terms ``r A``, ``clip(r) A`` and ``M w``."""
    log_ratio = logp - rows.ref_logp
    ratio = th.exp(log_ratio.clamp(max=MAX_LOG_RATIO))
    adv = rows.advantages
    unclipped, clipped = ratio * adv, th.clamp(ratio, 1 - eps, 1 + eps) * adv
    weight = rows.factor * rows.weight
    return -(weight * th.min(unclipped, clipped)).mean(-1), ratio, log_ratio, unclipped, clipped, weight


def gaussian_actor_mlp(model: Agent) -> Mlp | None:
    """The agent's actor (MLP and action head) as an :class:`Mlp` when it is SB3's stock Gaussian
    ``MlpPolicy`` on flat observations with ReLU or Tanh; None otherwise (autograd's path)."""
    layers = actor_layers(model.policy)
    if layers is None or type(model.policy.action_dist) is not DiagGaussianDistribution:
        return None
    return Mlp.of(layers)


def gaussian_loss_and_grads(
    mlp: Mlp, model: Agent, rows: AgentSamples, eps: float, bound_coef: float
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """``(loss, policy_loss, entropy, ratio, log_ratio)`` of one minibatch for the Gaussian actor
    ``mlp`` of ``model`` (see the module docstring), with dL/d(parameter) written into the actor's
    ``.grad`` (the MLP's weights and biases and ``log_std``); ``bound_coef``: c_b (0: no penalty)."""
    space, log_std = model.action_space, model.policy.log_std
    mean, inputs = mlp.forward(rows.obs.float())
    bounds = (space.low.reshape(-1), space.high.reshape(-1))
    terms, (d_mean, d_log_std) = gaussian_surrogate_grads(mean, log_std, rows, eps, model.ent_coef, bound_coef, *bounds)
    mlp.backward(inputs, d_mean)
    log_std.grad = d_log_std
    return terms


@th.no_grad()
def gaussian_surrogate_grads(
    mean: th.Tensor,
    log_std: th.Tensor,
    rows: AgentSamples,
    eps: float,
    ent_coef: float,
    bound_coef: float,
    low: np.ndarray,
    high: np.ndarray,
) -> tuple[tuple[th.Tensor, ...], tuple[th.Tensor, th.Tensor]]:
    """The module docstring's loss and its gradients in the Gaussian's mean and log-std.

    :param mean: ``(N, D)``, or ``(A, N, D)`` for stacked agents.
    :param log_std: ``(D,)``, or ``(A, 1, D)``.
    :param low: the action bounds, broadcastable to ``mean`` (used when ``bound_coef > 0``).
    :return: ``((loss, policy_loss, entropy, ratio, log_ratio), (dL/dmean, dL/dlog_std))``: the losses and
        the entropy are scalars (``(A,)`` stacked), ratio and log-ratio ``(..., N)``, the gradients
        shaped like ``mean`` and ``log_std``.
    """
    logp, entropy = gaussian_log_prob_and_entropy(mean, log_std, rows.actions)
    entropy = entropy.reshape(logp.shape[:-1])
    policy_loss, ratio, log_ratio, unclipped, clipped, weight = _surrogate_terms(logp, rows, eps)
    loss = policy_loss - ent_coef * entropy
    n = logp.shape[-1]
    takes_unclipped = (unclipped <= clipped) & (log_ratio < MAX_LOG_RATIO)  # d(r A)/dlog pi = r A
    d_logp = (th.where(takes_unclipped, weight * unclipped, 0.0) * (-1 / n))[..., None]
    inv_var = th.exp(-2 * log_std)
    diff = rows.actions - mean
    d_mean = d_logp * diff * inv_var
    d_log_std = (d_logp * (diff * diff * inv_var - 1)).sum(-2, keepdim=True).reshape(log_std.shape) - ent_coef
    if bound_coef > 0:
        loss = loss + bound_coef * bound_penalty(mean, low, high)
        inside = th.clamp(mean, th.as_tensor(low).to(mean), th.as_tensor(high).to(mean))
        d_mean = d_mean + bound_coef * (mean - inside) / n
    return (loss, policy_loss, entropy, ratio, log_ratio), (d_mean, d_log_std)
