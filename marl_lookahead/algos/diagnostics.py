"""Noise-floor diagnostics of the lookahead: policy steps in pi^k's local KL metric, and the same
diagnostics between two independent real updates on the halves of one real batch.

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
from collections.abc import Mapping, Sequence

import numpy as np
import torch as th

from marl_lookahead.algos.critic import CentralCritic
from marl_lookahead.algos.lookahead import action_distributions, mean_kl
from marl_lookahead.algos.policies import Agent, clone_models
from marl_lookahead.algos.rollout import AgentBatch, RolloutBatch
from marl_lookahead.algos.update import UpdateConfig, update_in_place

Steps = dict[str, th.Tensor]  # {agent: (N, D) displacement rows}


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


def steps(
    start: Mapping[str, th.distributions.Distribution], other: Mapping[str, th.distributions.Distribution]
) -> Steps:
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


def kl_gain(
    new: Mapping[str, th.distributions.Distribution],
    start: Mapping[str, th.distributions.Distribution],
    predictor: Mapping[str, th.distributions.Distribution],
) -> float:
    """``KL(new || start) - KL(new || predictor)`` averaged over agents (the paper's Figure 5)."""
    return float(np.mean([mean_kl(new[a], start[a]) - mean_kl(new[a], predictor[a]) for a in new]))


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


class Diagnostics:
    """When the noise floor is measured (every ``every`` iterations) and the RNG of its updates
    (:func:`step_logs` and :func:`floor_logs` compute the values).

    :param every: iterations between noise-floor measurements (0: never).
    :param seed: seeds the floor updates' own RNG (minibatches, HAPPO order), so that measuring the
        floor does not change training.
    """

    def __init__(self, every: int, seed: int | None) -> None:
        self.every = every
        self.rng = np.random.default_rng(None if seed is None else seed + 7919)

    def due(self, iteration: int) -> bool:
        """Whether iteration ``iteration`` (0-based) measures the floor."""
        return self.every > 0 and iteration % self.every == 0

    def floor_policies(
        self,
        start: Mapping[str, Agent],
        critic: CentralCritic | None,
        batch: RolloutBatch,
        config: UpdateConfig,
        order: Sequence[str] | None,
    ) -> tuple[dict[str, Agent], dict[str, Agent]]:
        """Two throw-away copies of the real update psi(mu, pi^k) (``config``), one on each half of
        ``batch``; call before the real update (they read the critic, never fit it)."""
        halves = split_by_env(batch)
        return tuple(
            update_in_place(clone_models(start), critic, half, config, self.rng, train_critic=False, order=order)[0]
            for half in halves
        )  # type: ignore[return-value]


def floor_logs(
    start: Mapping[str, th.distributions.Distribution],
    halves: tuple[Mapping[str, Agent], Mapping[str, Agent]],
    batch: RolloutBatch,
) -> dict[str, float]:
    """``kl_gain_floor`` (the gain of one half's step as a predictor of the other's, both ways,
    averaged) and ``step_cosine_floor`` (the cosine of the two halves' steps), on ``batch``'s states."""
    a, b = (action_distributions(models, batch) for models in halves)
    return {
        "kl_gain_floor": 0.5 * (kl_gain(a, start, b) + kl_gain(b, start, a)),
        "step_cosine_floor": cosine(steps(start, a), steps(start, b)),
    }


def step_logs(
    start: Mapping[str, th.distributions.Distribution],
    new: Mapping[str, th.distributions.Distribution],
    lookahead: Mapping[str, th.distributions.Distribution],
) -> dict[str, float]:
    """``step_cosine`` of the real step (pi^k -> ``new``) with the lookahead step (pi^k ->
    ``lookahead``, pi~ before any scaling), ``scale_star`` = alpha*, and ``kl_gain_lookahead``: the
    :func:`kl_gain` of pi~ itself as a predictor of ``new``, over every agent. Unlike ``kl_gain`` (of the
    behaviour mu, after ``lookahead_scale`` and ``first_agent``: an agent acting with pi^k has gain 0
    there) this is what ``kl_gain_floor`` measures for a half-batch step, so the two compare directly.
    All from the :func:`~marl_lookahead.algos.lookahead.action_distributions` of the three on the real batch."""
    real, ahead = steps(start, new), steps(start, lookahead)
    return {
        "step_cosine": cosine(real, ahead),
        "scale_star": best_scale(real, ahead),
        "kl_gain_lookahead": kl_gain(new, start, lookahead),
    }
