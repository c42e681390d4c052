"""An actor's training rows and its clipped surrogate, shared by the per-agent update
(:mod:`~marl_lookahead.algos.update`) and MAPPO's stacked one (:mod:`~marl_lookahead.algos.stacked_update`).

    r   = exp(min(log pi(a|o) - ref_logp, MAX_LOG_RATIO))
    L   = -mean(M w min(r A, clip(r, 1 - eps, 1 + eps) A))

over the last dimension (rows), so one call serves one agent's ``(N,)`` rows or a stack of agents'
``(A, N)``; ``ref_logp``, ``w`` (weight), ``M`` (factor) and ``A`` are the :class:`AgentSamples` columns.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from typing import Any

import torch as th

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
    log_ratio = logp - rows.ref_logp
    ratio = th.exp(log_ratio.clamp(max=MAX_LOG_RATIO))
    adv = rows.advantages
    surrogate = th.min(ratio * adv, th.clamp(ratio, 1 - eps, 1 + eps) * adv)
    return -(rows.factor * rows.weight * surrogate).mean(-1), ratio, log_ratio
