"""The lookahead's measurements of policy steps: the KL gain, steps in pi^k's local KL metric, and the
noise floor (the same measurements between two independent real updates on the halves of one batch).

The KL gain of a predictor pi' of pi^{k+1} is ``KL(pi^{k+1} || pi^k) - KL(pi^{k+1} || pi')`` on the real
batch (positive: pi' lies nearer pi^{k+1} than pi^k does; the paper's Figure 5).

A step from pi^k to a policy pi is represented, on each batch state, by its displacement in pi^k's
local KL (Fisher) metric, so that ``<Delta, Delta> ~= 2 KL(pi^k || pi)`` to second order:

- diagonal Gaussian: ``[(m - m_k) / s_k, sqrt(2) (log s - log s_k)]`` per action dimension
  (m, s the mean and std);
- categorical: ``(p - p_k) / sqrt(p_k)`` per action (0 where ``p_k = 0``, e.g. masked actions).

``<Delta, Delta~>`` is the mean over states of the row dot products, summed over agents. With Delta
the real step and Delta~ the lookahead step, ``step_cosine`` is their cosine and
``alpha* = <Delta, Delta~> / |Delta~|^2`` the scale s minimizing ``|Delta - s Delta~|`` (the best
predictor of pi^{k+1} of the form pi^k + s (pi~ - pi^k)). The noise floor repeats the measurements
between two throw-away copies of the real update, each on half the real batch (split by env copy):
a lookahead step predicts pi^{k+1} only where its gain and cosine beat the floor's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch as th

from marl_lookahead.algos.policies import Agent, action_distribution
from marl_lookahead.algos.rollout import AgentBatch, RolloutBatch, flatten

Steps = dict[str, th.Tensor]  # {agent: (N, D) displacement rows}
Distributions = Mapping[str, th.distributions.Distribution]  # {agent: torch action distribution on a batch}


@th.no_grad()
def action_distributions(models: Mapping[str, Agent], batch: RolloutBatch) -> dict[str, th.distributions.Distribution]:
    """Each agent's torch action distribution on the batch's observations, flattened to ``(T * n,)``
    (masked by the batch's action masks, where it has them)."""
    out = {}
    for agent, model in models.items():
        part, device = batch.agents[agent], model.policy.device
        flat = th.as_tensor(flatten(part.obs), device=device)
        mask = None
        if part.action_mask is not None:
            mask = th.as_tensor(flatten(part.action_mask), device=device)
        out[agent] = action_distribution(model, flat, mask).distribution
    return out


def shared_distributions(
    batch: RolloutBatch, *model_sets: Mapping[str, Agent]
) -> list[dict[str, th.distributions.Distribution]]:
    """:func:`action_distributions` of each ``{agent: model}`` set on ``batch``, with one forward pass per
    distinct model object (sets often share models, e.g. the behaviour and pi~); call it only when none
    of the models changes between the sets."""
    known: dict[int, th.distributions.Distribution] = {}
    out = []
    for models in model_sets:
        for agent, model in models.items():
            if id(model) not in known:
                known[id(model)] = action_distributions({agent: model}, batch)[agent]
        out.append({agent: known[id(model)] for agent, model in models.items()})
    return out


def mean_kl(p: th.distributions.Distribution, q: th.distributions.Distribution) -> float:
    """``KL(p || q)`` summed over action dimensions, averaged over the batch."""
    kl = th.distributions.kl_divergence(p, q)
    return float((kl.sum(-1) if kl.dim() > 1 else kl).mean())


def kl_gain_logs(start: Distributions, new: Distributions, predictor: Distributions) -> dict[str, float]:
    """The KL gain of ``predictor`` as a predictor of ``new`` from ``start``, per agent
    (``<agent>/kl_gain``, with its two terms ``<agent>/kl_new_start`` and ``<agent>/kl_new_lookahead``)
    and averaged over agents (``kl_gain``)."""
    logs, gains = {}, []
    for agent in new:
        to_start = mean_kl(new[agent], start[agent])
        to_predictor = mean_kl(new[agent], predictor[agent])
        gains.append(to_start - to_predictor)
        logs.update({
            f"{agent}/kl_gain": gains[-1],
            f"{agent}/kl_new_start": to_start,
            f"{agent}/kl_new_lookahead": to_predictor,
        })  # fmt: skip
    logs["kl_gain"] = float(np.mean(gains))
    return logs


def kl_gain(start: Distributions, new: Distributions, predictor: Distributions) -> float:
    """:func:`kl_gain_logs`' ``kl_gain``: the gain averaged over agents."""
    return kl_gain_logs(start, new, predictor)["kl_gain"]


def step_rows(start: th.distributions.Distribution, other: th.distributions.Distribution) -> th.Tensor:
    """``(N, D)`` displacement from ``start`` to ``other`` on N states in ``start``'s local KL metric
    (a diagonal ``Normal`` or a ``Categorical`` over ``(N, A)``)."""
    if isinstance(start, th.distributions.Normal):
        mean = (other.loc - start.loc) / start.scale
        log_std = math.sqrt(2.0) * (other.scale.log() - start.scale.log())
        return th.cat([mean.reshape(len(mean), -1), log_std.reshape(len(mean), -1)], dim=1)
    if isinstance(start, th.distributions.Categorical):
        p, q = start.probs, other.probs
        return th.where(p > 0, (q - p) / p.clamp_min(1e-12).sqrt(), th.zeros_like(p))
    raise TypeError(f"step_rows supports Normal and Categorical distributions, got {type(start).__name__}")


def steps(start: Distributions, other: Distributions) -> Steps:
    """:func:`step_rows` of every agent."""
    return {agent: step_rows(start[agent], other[agent]) for agent in start}


def inner(a: Steps, b: Steps) -> float:
    """``<a, b>``: per agent the mean over states of the row dot products, summed over agents."""
    return float(sum((a[agent] * b[agent]).sum(-1).mean() for agent in a))


def cosine(a: Steps, b: Steps) -> float:
    """The cosine of two steps in the metric (NaN if either is zero)."""
    norm = math.sqrt(inner(a, a) * inner(b, b))
    return inner(a, b) / norm if norm > 0 else math.nan


def best_scale(real: Steps, lookahead: Steps) -> float:
    """alpha* = <real, lookahead> / |lookahead|^2 (NaN if the lookahead step is zero)."""
    norm = inner(lookahead, lookahead)
    return inner(real, lookahead) / norm if norm > 0 else math.nan


def split_by_env(batch: RolloutBatch) -> tuple[RolloutBatch, RolloutBatch]:
    """The batch's first ``n // 2`` env copies and the rest (two independent halves)."""
    if batch.n_envs < 2:
        raise ValueError(f"the noise floor needs a real batch of >= 2 env copies (n_envs), got {batch.n_envs}")
    half = batch.n_envs // 2

    def part(columns: slice) -> RolloutBatch:
        agents = {
            agent: AgentBatch(
                a.obs[:, columns], a.next_obs[:, columns], a.actions[:, columns], a.log_prob[:, columns],
                None if a.action_mask is None else a.action_mask[:, columns],
            )
            for agent, a in batch.agents.items()
        }  # fmt: skip
        arrays = (batch.state, batch.next_state, batch.reward, batch.terminated, batch.truncated, batch.valid)
        return RolloutBatch(agents, *(x[:, columns] for x in arrays))

    return part(slice(0, half)), part(slice(half, None))


def floor_logs(
    start: Distributions, halves: tuple[Mapping[str, Agent], Mapping[str, Agent]], batch: RolloutBatch
) -> dict[str, float]:
    """``kl_gain_floor`` (the gain of one half's step as a predictor of the other's, both ways,
    averaged) and ``step_cosine_floor`` (the cosine of the two halves' steps), on ``batch``'s states."""
    a, b = (action_distributions(models, batch) for models in halves)
    return {
        "kl_gain_floor": 0.5 * (kl_gain(start, a, b) + kl_gain(start, b, a)),
        "step_cosine_floor": cosine(steps(start, a), steps(start, b)),
    }


def step_logs(start: Distributions, new: Distributions, lookahead: Distributions) -> dict[str, float]:
    """``step_cosine`` of the real step (pi^k -> ``new``) with the lookahead step (pi^k ->
    ``lookahead``, pi~ before any scaling), ``scale_star`` = alpha*, and ``kl_gain_lookahead``: the
    :func:`kl_gain` of pi~ itself as a predictor of ``new``, over every agent. Unlike ``kl_gain`` (of the
    behaviour mu, after ``lookahead_scale`` and ``first_agent``: an agent acting with pi^k has gain 0
    there) this is what ``kl_gain_floor`` measures for a half-batch step, so the two compare directly.
    All from the :func:`action_distributions` of the three on the real batch."""
    real, ahead = steps(start, new), steps(start, lookahead)
    return {
        "step_cosine": cosine(real, ahead),
        "scale_star": best_scale(real, ahead),
        "kl_gain_lookahead": kl_gain(start, new, lookahead),
    }
