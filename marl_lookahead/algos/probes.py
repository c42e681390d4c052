"""The probes beside the real step: measurements that read an iteration and never change training.

:class:`Probes` is called twice per iteration, around the real update ``pi^{k+1} = psi(mu, pi^k)``:
:meth:`Probes.before_update` (pi^k's action distributions on the real batch and, every
``diagnostic_every`` iterations, the noise floor's two throw-away half-batch updates, on their own RNG)
and :meth:`Probes.after_update`, which logs

- ``actions/``: how far pi^{k+1}'s Gaussian means (and pi~'s, ``<agent>/lookahead_mean_...``) lie outside
  the action box (:func:`~marl_lookahead.algos.action_bounds.bound_logs`);
- ``lookahead/`` in a lookahead iteration: pi~'s KL from pi^k in the twin (``<agent>/lookahead_kl``), the
  real update's joint ratio and behaviour weights, the KL gain of mu, ``step_cosine``, ``scale_star``
  (alpha*) and ``kl_gain_lookahead`` (:mod:`~marl_lookahead.algos.diagnostics`);
- the noise floor (``kl_gain_floor``, ``step_cosine_floor``) when it was measured.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from marl_lookahead.algos.action_bounds import bound_logs
from marl_lookahead.algos.critic import CentralCritic
from marl_lookahead.algos.diagnostics import (
    Distributions,
    action_distributions,
    floor_logs,
    kl_gain_logs,
    shared_distributions,
    split_by_env,
    step_logs,
)
from marl_lookahead.algos.forecast import Proposal
from marl_lookahead.algos.iteration_log import IterationStats
from marl_lookahead.algos.policies import Agent, clone_models
from marl_lookahead.algos.rollout import RolloutBatch
from marl_lookahead.algos.update import UpdateConfig, UpdateStats, update_in_place
from marl_lookahead.algos.utils import timed

FLOOR_SEED_OFFSET = 7919  # the noise floor's updates draw from seed + this


class Probes:
    """The measurements of one trainer (see the module).

    :param diagnostic_every: iterations between noise-floor measurements (0: never).
    :param seed: seeds the floor updates' own RNG (minibatches, HAPPO order), so that measuring the floor
        does not change training.
    :param critic: the trainer's centralized critic (the floor's updates read it, never fit it).
    """

    def __init__(self, diagnostic_every: int, seed: int | None, critic: CentralCritic | None) -> None:
        self.every, self.critic = diagnostic_every, critic
        self.rng = np.random.default_rng(None if seed is None else seed + FLOOR_SEED_OFFSET)
        self._start: Distributions | None = None  # pi^k on the real batch
        self._halves: tuple[dict[str, Agent], dict[str, Agent]] | None = None  # the floor's two updates

    def floor_due(self, iteration: int) -> bool:
        """Whether iteration ``iteration`` (0-based) measures the noise floor."""
        return self.every > 0 and iteration % self.every == 0

    def before_update(
        self, pi_k: Mapping[str, Agent], batch: RolloutBatch, mu: Proposal, order: Sequence[str] | None,
        config: UpdateConfig, iteration: int, times: dict[str, float],
    ) -> None:  # fmt: skip
        """Measure what the real update will change: pi^k's distributions on ``batch`` (when a lookahead
        step or the floor needs them) and the floor's two throw-away copies of the real update
        psi(mu, pi^k) (``config``), one on each half of ``batch``."""
        floor = self.floor_due(iteration)
        self._start = action_distributions(pi_k, batch) if mu.lookahead is not None or floor else None
        self._halves = None
        if floor:
            with timed(times, "diagnostics"):
                self._halves = floor_policies(pi_k, self.critic, batch, config, order, self.rng)

    def after_update(
        self, pi_k1: Mapping[str, Agent], batch: RolloutBatch, mu: Proposal, update: UpdateStats,
        stats: IterationStats,
    ) -> None:  # fmt: skip
        """Log the iteration's measurements into ``stats`` (``actions``, ``lookahead``, ``diagnostics``)."""
        if mu.lookahead is None:
            stats.actions.update(bound_logs(pi_k1, batch))
        else:
            # one forward pass per distinct model: mu is pi~ itself for every agent at alpha = 1
            after, behaviour, ahead = shared_distributions(batch, pi_k1, mu.behaviour, mu.lookahead)
            stats.actions.update(bound_logs(pi_k1, batch, distributions=after))
            stats.actions.update(bound_logs(mu.lookahead, batch, name="lookahead_mean", distributions=ahead))  # pi~'s
            stats.lookahead.update(update_logs(mu.update, update))
            stats.lookahead.update(kl_gain_logs(self._start, after, behaviour))
            stats.diagnostics.update(step_logs(self._start, after, ahead))
        if self._halves is not None:
            with timed(stats.times, "diagnostics"):
                stats.diagnostics.update(floor_logs(self._start, self._halves, batch))
        self._start, self._halves = None, None


def floor_policies(
    start: Mapping[str, Agent], critic: CentralCritic | None, batch: RolloutBatch, config: UpdateConfig,
    order: Sequence[str] | None, rng: np.random.Generator,
) -> tuple[dict[str, Agent], dict[str, Agent]]:  # fmt: skip
    """Two throw-away copies of the real update psi(mu, ``start``) (``config``), one on each half of
    ``batch`` (:func:`~marl_lookahead.algos.diagnostics.split_by_env`), drawing from ``rng``; call before
    the real update (they read the critic, never fit it)."""
    first, second = (
        update_in_place(clone_models(start), critic, half, config, rng, train_critic=False, order=order)[0]
        for half in split_by_env(batch)
    )
    return first, second


def update_logs(lookahead_stats: UpdateStats | None, real_stats: UpdateStats) -> dict[str, float]:
    """How far pi~ moved from pi^k in the twin (None: no twin pass, a twin-free forecast), the real
    update's joint ratio and behaviour weights."""
    logs = {}
    if lookahead_stats is not None:
        logs = {f"{agent}/lookahead_kl": values["approx_kl"] for agent, values in lookahead_stats.agents.items()}
    logs.update({f"rho_{key}": value for key, value in real_stats.rho.items()})
    for agent, values in real_stats.agents.items():
        logs[f"{agent}/weight_mean"] = values["weight_mean"]
        logs[f"{agent}/weight_max"] = values["weight_max"]
    return logs
