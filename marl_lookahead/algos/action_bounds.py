"""How far the agents' Gaussian means lie outside their Box action bounds: the ``actions/`` metric and
the actor-loss penalty that pulls them back.

SB3's ``MlpPolicy`` Gaussian has an unbounded mean; the env receives the sampled action clipped to
``[low, high]``. Per state and action dimension the excess is

    e_d = max(0, m_d - high_d) + max(0, low_d - m_d)        (0 inside the box)

The metric is ``mean_n ||e_n||_2`` (in action units) and the fraction of states with any ``e_d > 0``;
the penalty (``UpdateConfig.mean_bound_coef``) is ``0.5 mean_n sum_d e_d^2``, whose gradient with
respect to the mean is ``e / N`` with the sign that moves the mean back to the nearest bound. It is zero,
with zero gradient, inside the box, so exported models stay plain SB3 policies.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch as th
from gymnasium import spaces

from marl_lookahead.algos.policies import Agent, action_distribution
from marl_lookahead.algos.rollout import RolloutBatch, flatten


def mean_excess(mean: th.Tensor, low: np.ndarray, high: np.ndarray) -> th.Tensor:
    """``(N, D)`` distance of each mean component outside ``[low, high]`` (``(D,)`` bounds, or any shape
    broadcastable to ``mean``; 0 inside)."""
    low_t = th.as_tensor(low, dtype=mean.dtype, device=mean.device)
    high_t = th.as_tensor(high, dtype=mean.dtype, device=mean.device)
    return th.relu(mean - high_t) + th.relu(low_t - mean)


def mean_bound_penalty(model: Agent, obs: th.Tensor, dist: object | None = None) -> th.Tensor:
    """``0.5 mean_n sum_d e_d^2`` of the agent's Gaussian mean on ``obs`` (N, ...), differentiable in
    the policy's parameters; ``dist``: the agent's SB3 distribution on ``obs`` when already computed.
    Zero (a constant) for agents without Box actions."""
    space = model.action_space
    if not isinstance(space, spaces.Box):
        return th.zeros((), device=obs.device)
    dist = action_distribution(model, obs) if dist is None else dist
    return bound_penalty(dist.distribution.loc.reshape(len(obs), -1), space.low.reshape(-1), space.high.reshape(-1))


def bound_penalty(mean: th.Tensor, low: np.ndarray, high: np.ndarray) -> th.Tensor:
    """``0.5 mean_n sum_d e_d^2`` of Gaussian means ``(..., N, D)`` outside ``[low, high]`` (bounds
    broadcastable to the means, e.g. ``(D,)``): a scalar, or ``(...)`` for stacked agents."""
    return 0.5 * mean_excess(mean, low, high).square().sum(-1).mean(-1)


@th.no_grad()
def bound_logs(
    models: Mapping[str, Agent], batch: RolloutBatch, name: str = "mean",
    distributions: Mapping[str, th.distributions.Distribution] | None = None,
) -> dict[str, float]:  # fmt: skip
    """Per Box-action agent, on the batch's observations: ``<agent>/<name>_out_of_bounds`` (mean over
    states of ``||e||_2``, action units) and ``<agent>/<name>_out_of_bounds_fraction`` (states with any
    component outside the box). Agents with other action spaces are left out. ``distributions``: the
    agents' torch action distributions on the batch's flattened observations, where already computed
    (:func:`~marl_lookahead.algos.diagnostics.action_distributions`), which saves the forward passes."""
    logs = {}
    for agent, model in models.items():
        space = model.action_space
        if not isinstance(space, spaces.Box):
            continue
        if distributions is None:
            obs = th.as_tensor(flatten(batch.agents[agent].obs), device=model.policy.device)
            loc = action_distribution(model, obs).distribution.loc
        else:
            loc = distributions[agent].loc
        mean = loc.reshape(len(loc), -1)
        excess = mean_excess(mean, space.low.reshape(-1), space.high.reshape(-1))
        logs[f"{agent}/{name}_out_of_bounds"] = float(excess.norm(dim=-1).mean())
        logs[f"{agent}/{name}_out_of_bounds_fraction"] = float((excess > 0).any(-1).float().mean())
    return logs
