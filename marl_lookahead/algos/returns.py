"""Return and advantage estimators: GAE and V-trace on time-major rollouts.

All arrays are ``(T, n)``: T steps of n parallel envs. ``next_values[t]`` is V of the state reached by
step t (the final state where an episode ended at t), so both estimators cut the recursion where an
episode ended, bootstrap truncated episodes from their final state and give terminal states value 0.
"""

from __future__ import annotations

import numpy as np

ADVANTAGE_MODES = ("action", "lambda")


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalized advantage estimation.

    ``delta_t = r_t + gamma (1 - term_t) V(s'_t) - V(s_t)`` and
    ``A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}``.

    :return: ``(returns, advantages)``, both ``(T, n)`` float64, with ``returns = A + V``.
    """
    r, v, nv, term, done = _as_arrays(rewards, values, next_values, terminated, truncated)
    delta = r + gamma * (1.0 - term) * nv - v
    adv = np.zeros_like(delta)
    running = np.zeros(delta.shape[1])
    for t in reversed(range(delta.shape[0])):
        running = delta[t] + gamma * gae_lambda * (1.0 - done[t]) * running
        adv[t] = running
    return adv + v, adv


def vtrace(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    log_rho: np.ndarray,
    gamma: float,
    gae_lambda: float,
    rho_bar: float = 1.0,
    c_bar: float = 1.0,
    advantage: str = "action",
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """V-trace targets of the target policy from data of a behaviour policy (IMPALA, with lambda).

    ``rho_t = exp(log_rho_t)`` (target / behaviour probability of the sampled action),
    ``rhobar_t = min(rho_bar, rho_t)``, ``c_t = lambda min(c_bar, rho_t)``,
    ``v_t - V(s_t) = rhobar_t delta_t + gamma c_t (1 - done_t) (v_{t+1} - V(s_{t+1}))``.

    :param advantage: ``"action"`` (default): the advantage of the sampled action itself under the
        target policy, ``A_t = delta_t + gamma lambda (1 - done_t) (v_{t+1} - V(s_{t+1}))``: no
        importance weight at step t, V-trace corrections from t+1 on. This is the
        ``A_{pi^k}(s, a)`` of the paper's objective J(pi, mu) (eq. 11), where the joint action
        comes from mu on purpose. ``"lambda"``: ``A_t = v_t - V(s_t)``, which also weights step t by
        ``rhobar_t``. Both equal GAE(gamma, lambda) when rho = 1.
    :param valid: ``(T, n)`` bool; where False (a step that must not be learned from, e.g. a reset
        after NaN/inf) ``delta_t`` is taken as 0, so that step has advantage 0 and target ``V(s_t)``
        and the episode counts as truncated at ``s_t``.
    :return: ``(targets v, advantages)``, both ``(T, n)`` float64.
    """
    if advantage not in ADVANTAGE_MODES:
        raise ValueError(f"advantage={advantage!r} is not allowed; use one of {ADVANTAGE_MODES}")
    if not (rho_bar > 0 and c_bar > 0):
        raise ValueError(f"rho_bar={rho_bar} and c_bar={c_bar} must both be > 0")
    r, v, nv, term, done = _as_arrays(rewards, values, next_values, terminated, truncated)
    rho = np.exp(np.asarray(log_rho, dtype=np.float64))
    if rho.shape != r.shape:
        raise ValueError(f"log_rho has shape {rho.shape}; expected {r.shape} like rewards")
    rho_clipped = np.minimum(rho_bar, rho)
    c = gae_lambda * np.minimum(c_bar, rho)
    delta = r + gamma * (1.0 - term) * nv - v
    if valid is not None:
        delta = np.where(valid, delta, 0.0)
    correction = np.zeros_like(delta)  # v_t - V(s_t)
    later = np.zeros_like(delta)  # v_{t+1} - V(s_{t+1}) inside the trajectory, 0 where it ends
    running = np.zeros(delta.shape[1])
    for t in reversed(range(delta.shape[0])):
        later[t] = (1.0 - done[t]) * running
        running = rho_clipped[t] * delta[t] + gamma * c[t] * later[t]
        correction[t] = running
    targets = v + correction
    if advantage == "lambda":
        return targets, correction
    return targets, delta + gamma * gae_lambda * later


def _as_arrays(rewards, values, next_values, terminated, truncated):
    r = np.asarray(rewards, dtype=np.float64)
    if r.ndim != 2:
        raise ValueError(f"rewards must be 2-D (T, n_envs); got shape {r.shape}")
    arrays = [np.asarray(x, dtype=np.float64) for x in (values, next_values, terminated, truncated)]
    for name, x in zip(("values", "next_values", "terminated", "truncated"), arrays):
        if x.shape != r.shape:
            raise ValueError(f"{name} has shape {x.shape}; expected {r.shape} like rewards")
    v, nv, term, trunc = arrays
    return r, v, nv, term, np.maximum(term, trunc)
