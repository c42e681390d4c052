"""Checks every vector backend shares (sync/async/ray, the native MA-MuJoCo and SMAX vector envs):
NaN/inf detection in what the copies return, cutting the episodes that held NaN/inf, the batched action
checks and action-mask detection.

A leaf module (numpy, gymnasium and :mod:`~marl_lookahead.envs.errors`), so that the native vector envs do not import
:mod:`marl_lookahead.envs.vector`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from marl_lookahead.envs.errors import NonFiniteEnvError

ON_NON_FINITE = ("ignore", "reset", "raise")


class NonFiniteChecks:
    """NaN/inf detection shared by the vector envs; needs ``possible_agents``, ``num_envs``,
    ``on_non_finite`` and a ``non_finite_count`` attribute."""

    possible_agents: list[str]
    num_envs: int
    on_non_finite: str
    non_finite_count: int

    def _non_finite(
        self, obs: dict[str, np.ndarray], state: np.ndarray, step: tuple | None = None
    ) -> dict[int, list[str]]:
        """``{copy: [what held NaN/inf]}``; ``step = (rewards, final_obs, final_state, done)`` adds the
        reward and, where ``done``, the final obs/state."""
        parts = [("state", state, None)] + [(f"obs of {a}", obs[a], None) for a in self.possible_agents]
        if step is not None:
            rewards, final_obs, final_state, done = step
            parts += [("reward", rewards, None), ("final state", final_state, done)]
            parts += [(f"final obs of {a}", final_obs[a], done) for a in self.possible_agents]
        bad: dict[int, list[str]] = {}
        for what, array, where in parts:
            if not np.issubdtype(array.dtype, np.inexact) or np.isfinite(array).all():
                continue
            rows = ~np.isfinite(array.reshape(self.num_envs, -1)).all(axis=1)
            for i in np.flatnonzero(rows if where is None else rows & where):
                bad.setdefault(int(i), []).append(what)
        return dict(sorted(bad.items()))

    def _count(self, bad: dict[int, list[str]]) -> np.ndarray:
        """Add the flagged copies to :attr:`non_finite_count`; returns them as a bool mask ``(n,)``."""
        self.non_finite_count += len(bad)
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[list(bad)] = True
        return mask

    def _raise_non_finite(self, bad: dict[int, list[str]], what: str) -> None:
        index, parts = next(iter(bad.items()))
        others = f" (also env(s) {list(bad)[1:]})" if len(bad) > 1 else ""
        hint = "" if what == "reset" else "; on_non_finite='reset' resets such copies instead"
        raise NonFiniteEnvError(
            f"env {index} returned NaN/inf in its {', '.join(parts)} after {what}{others} "
            f"(on_non_finite={self.on_non_finite!r}{hint})",
            index,
            parts,
        )


def cut_episodes(
    mask: np.ndarray,
    rewards: np.ndarray,
    final_obs: dict[str, np.ndarray],
    final_state: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
) -> np.ndarray:
    """End the episodes of the copies in ``mask`` ``(n,)`` that returned NaN/inf (``on_non_finite="reset"``),
    in place: their ``rewards`` ``(n,)``, ``final_obs`` ``{agent: (n, ...)}`` and ``final_state`` ``(n, ...)``
    get NaN/inf replaced by 0, and they count as truncated, not terminated. Returns ``done`` ``(n,)``."""
    for array in (rewards, final_state, *final_obs.values()):
        array[mask] = np.nan_to_num(array[mask], nan=0.0, posinf=0.0, neginf=0.0)
    terminated[mask], truncated[mask] = False, True
    return terminated | truncated


def infos_have_action_masks(infos: Mapping[str, Mapping[str, Any]], agents: list[str]) -> bool:
    """Whether one env's reset infos ``{agent: info}`` carry ``"action_mask"``; some agents with and
    some without raise ``ValueError`` (masks are per agent, for all of them)."""
    flags = {agent: "action_mask" in infos.get(agent, {}) for agent in agents}
    if any(flags.values()) and not all(flags.values()):
        raise ValueError(
            f"the env's reset infos carry 'action_mask' for some agents only ({flags}); give every agent one"
        )
    return all(flags.values())


def batch_actions(
    actions: Any, agents: list[str], action_spaces: Mapping[str, spaces.Space], n: int
) -> dict[str, np.ndarray]:
    """The batched actions ``{agent: (n, ...)}`` as arrays; ``ValueError`` naming the agent, env and
    allowed values."""
    if not isinstance(actions, Mapping):
        raise ValueError(f"actions must be a dict {{agent: array (n, ...)}}, got {type(actions).__name__}")
    missing = [agent for agent in agents if agent not in actions]
    if missing:
        raise ValueError(f"actions are missing agents {missing}; expected keys {agents}")
    unknown = [agent for agent in actions if agent not in action_spaces]
    if unknown:
        raise ValueError(f"actions have unknown agents {unknown}; expected keys {agents}")
    return {agent: batch_action(agent, actions[agent], action_spaces[agent], n) for agent in agents}


def batch_action(agent: str, action: Any, space: spaces.Space, n: int) -> np.ndarray:
    """One agent's actions for ``n`` copies, checked against its single-env space."""
    if (
        type(action) is np.ndarray
        and isinstance(space, spaces.Box)
        and action.dtype == space.dtype
        and action.shape == (n, *space.shape)
        and np.isfinite(action).all()
    ):
        return action  # the common case, checked in one pass (what the full checks below accept as is)
    try:
        array = np.asarray(action)
    except Exception as error:  # e.g. ragged nested lists
        raise ValueError(f"actions[{agent!r}] is not array-like: {error}") from None
    if isinstance(space, spaces.Discrete):
        low, high = int(space.start), int(space.start + space.n)
        allowed = f"shape ({n},) of integers in [{low}, {high})"
        if array.shape != (n,):
            raise ValueError(f"actions[{agent!r}] must have {allowed}, got shape {array.shape}")
        integral = np.issubdtype(array.dtype, np.floating) and (array == np.round(array)).all()
        if not (np.issubdtype(array.dtype, np.integer) or integral):  # integral floats: e.g. sampled ones
            raise ValueError(f"actions[{agent!r}] must have {allowed}, got {array.dtype} values {array!r}")
        outside = np.flatnonzero((array < low) | (array >= high))  # NaN is caught above, inf here
        if outside.size:
            i = outside[0]
            raise ValueError(f"actions[{agent!r}] must have {allowed}; env {i} got {array[i]}")
        return array.astype(np.int64, copy=False)
    if isinstance(space, spaces.Box):
        allowed = f"shape {(n, *space.shape)} of finite real numbers"
        if array.shape != (n, *space.shape):
            raise ValueError(f"actions[{agent!r}] must have {allowed}, got shape {array.shape}")
        if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_) or np.iscomplexobj(array):
            raise ValueError(f"actions[{agent!r}] must have {allowed}, got dtype {array.dtype}")
        with np.errstate(over="ignore", invalid="ignore"):
            array = array.astype(space.dtype, copy=False)
        rows = [] if np.isfinite(array).all() else np.flatnonzero(~np.isfinite(array.reshape(n, -1)).all(axis=1))
        if len(rows):
            raise ValueError(
                f"actions[{agent!r}] must have {allowed} (as {space.dtype}); env {rows[0]} got {array[rows[0]]!r}"
            )
        return array
    return array  # other spaces: the env checks its own actions
