"""Checks of the action dicts handed to ``ParallelEnv.step`` (shared by all our envs)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces


def check_actions(
    actions: Any, agents: Sequence[str], action_spaces: Mapping[str, spaces.Space]
) -> dict[str, np.ndarray]:
    """Validate one joint action and return it as ``{agent: np.ndarray}``.

    Box actions must have the agent's shape and be finite (out-of-bounds values are allowed; the env
    clips them). Discrete actions must be integers in ``[0, n)``. Raises ``ValueError`` naming the
    agent, the bad value and what is allowed.
    """
    if not isinstance(actions, Mapping):
        raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
    missing = [agent for agent in agents if agent not in actions]
    extra = [agent for agent in actions if agent not in action_spaces]
    if missing or extra:
        raise ValueError(
            f"actions must have exactly one entry per agent {list(agents)}; missing: {missing}, unknown: {extra}"
        )
    return {agent: check_action(agent, actions[agent], action_spaces[agent]) for agent in agents}


def check_action(agent: str, action: Any, space: spaces.Space) -> np.ndarray:
    """Validate one agent's action against its space (see :func:`check_actions`)."""
    try:
        array = np.asarray(action)
    except Exception as error:  # e.g. ragged nested lists
        raise ValueError(f"action for {agent!r} is not array-like: {action!r} ({error})") from None
    if isinstance(space, spaces.Discrete):
        if array.shape != () or not np.issubdtype(array.dtype, np.integer) and not _integral(array):
            raise ValueError(
                f"action for {agent!r} must be one integer in [{space.start}, {space.start + space.n}), got {action!r}"
            )
        value = int(array)
        if not space.start <= value < space.start + space.n:
            raise ValueError(
                f"action for {agent!r} must be an integer in [{space.start}, {space.start + space.n}), got {value}"
            )
        return np.asarray(value, dtype=np.int64)
    if isinstance(space, spaces.Box):
        if array.shape != space.shape:
            raise ValueError(f"action for {agent!r} must have shape {space.shape}, got shape {array.shape}")
        if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_):
            raise ValueError(f"action for {agent!r} must be numeric, got dtype {array.dtype}")
        if np.iscomplexobj(array) or not np.all(np.isfinite(array)):
            raise ValueError(f"action for {agent!r} must be finite real numbers, got {array!r}")
        return array.astype(space.dtype, copy=False)
    raise ValueError(f"agent {agent!r} has an unsupported action space {space}")


def _integral(array: np.ndarray) -> bool:
    """True for a real floating scalar with an integral value (e.g. 2.0 from a sampled float)."""
    return np.issubdtype(array.dtype, np.floating) and np.isfinite(array) and float(array).is_integer()
