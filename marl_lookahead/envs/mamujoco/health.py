"""Termination rules of the v5 envs as conditions on quantities, evaluated on batches of states.

Each rule reads the env's own parameters (``healthy_z_range`` etc., so ``gym_kwargs`` are honoured)
and mirrors its ``is_healthy``: Hopper and Walker2d use strict ranges on qpos[1] (z) and qpos[2]
(angle), Hopper also on every entry of ``(qpos[2:], qvel)`` (unclipped velocities); Humanoid a strict
range on qpos[2]; Ant an inclusive range on qpos[2] plus finiteness (of the qpos/qvel entries the
observation holds: x and y are not in it). Envs that never terminate, or built with
``terminate_when_unhealthy=False``, have no rule.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from marl_lookahead.envs.mamujoco.quantities import Quantity


@dataclass(frozen=True)
class HealthRule:
    """Healthy iff every ``ranges`` quantity lies in its range (open, or closed when ``inclusive``)
    and every ``finite`` quantity is finite; the episode terminates when unhealthy."""

    ranges: tuple[tuple[Quantity, float, float], ...]
    inclusive: bool = False
    finite: tuple[Quantity, ...] = ()

    @property
    def quantities(self) -> list[Quantity]:
        """Every quantity the rule reads."""
        return [q for q, _, _ in self.ranges] + list(self.finite)


class CompiledHealthRule:
    """A :class:`HealthRule` bound to column indices of the state vector."""

    def __init__(self, rule: HealthRule, columns: dict[Quantity, int]):
        self._columns = np.array([columns[q] for q, _, _ in rule.ranges], dtype=np.int64)
        self._low = np.array([low for _, low, _ in rule.ranges], dtype=np.float64)
        self._high = np.array([high for _, _, high in rule.ranges], dtype=np.float64)
        self._finite = np.array([columns[q] for q in rule.finite], dtype=np.int64)
        self._inclusive = rule.inclusive

    def is_terminal(self, states: np.ndarray) -> np.ndarray:
        """``(..., S)`` states -> ``(...,)`` bool, True where the rule says the episode ended."""
        values = states[..., self._columns]
        if self._inclusive:
            inside = (values >= self._low) & (values <= self._high)
        else:
            inside = (values > self._low) & (values < self._high)
        healthy = inside.all(axis=-1) & np.isfinite(states[..., self._finite]).all(axis=-1)
        return ~healthy


def hopper_rule(env: MujocoEnv, layout: Sequence[Quantity]) -> HealthRule | None:
    """Hopper-v5: z, angle and every entry of (qpos[2:], raw qvel) in their open ranges."""
    if not env._terminate_when_unhealthy:
        return None
    low, high = env._healthy_state_range
    state = [Quantity("qpos", a) for a in range(2, env.model.nq)] + [Quantity("qvel", a) for a in range(env.model.nv)]
    return HealthRule(
        ranges=_z_and_angle(env) + tuple((q, low, high) for q in state),
    )


def walker_rule(env: MujocoEnv, layout: Sequence[Quantity]) -> HealthRule | None:
    """Walker2d-v5: z and angle in their open ranges."""
    if not env._terminate_when_unhealthy:
        return None
    return HealthRule(ranges=_z_and_angle(env))


def humanoid_rule(env: MujocoEnv, layout: Sequence[Quantity]) -> HealthRule | None:
    """Humanoid-v5: torso height qpos[2] in the open ``healthy_z_range``."""
    if not env._terminate_when_unhealthy:
        return None
    low, high = env._healthy_z_range
    return HealthRule(ranges=((Quantity("qpos", 2), low, high),))


def ant_rule(env: MujocoEnv, layout: Sequence[Quantity]) -> HealthRule | None:
    """Ant-v5: torso height qpos[2] in the closed ``healthy_z_range`` and a finite state."""
    if not env._terminate_when_unhealthy:
        return None
    low, high = env._healthy_z_range
    finite = tuple(q for q in layout if q.field in ("qpos", "qvel") and q.clip is None)
    return HealthRule(ranges=((Quantity("qpos", 2), low, high),), inclusive=True, finite=finite)


def _z_and_angle(env: MujocoEnv) -> tuple[tuple[Quantity, float, float], ...]:
    (z_low, z_high), (angle_low, angle_high) = env._healthy_z_range, env._healthy_angle_range
    return ((Quantity("qpos", 1), z_low, z_high), (Quantity("qpos", 2), angle_low, angle_high))
