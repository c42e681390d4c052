"""Gymnasium v5's rewards, terminations and step infos, computed for ``B`` copies at once.

Each :class:`BatchedRobot` reads the env's own parameters (so ``gym_kwargs`` such as
``ctrl_cost_weight`` are honoured) and reproduces the single env's ``step`` arithmetic operation by
operation on ``(B, ...)`` arrays of ``MjData`` fields, so the numbers are bit-identical to stepping
the copies one by one. Two parts stay per copy because a batched numpy call would not round the same
way: Euclidean norms (``np.linalg.norm`` of one vector is a BLAS dot product) and Humanoid's centre of
mass (an ``einsum``); they are loops over the copies on values already read.

``fields`` maps each ``MjData`` field a robot reads to its ``(B, size)`` array of the copies' current
values (``cfrc_ext`` flattened to ``(B, nbody * 6)`` etc.).
"""

from __future__ import annotations

import types
from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from marl_lookahead.envs.mamujoco.coupled import CoupledHalfCheetahEnv

Fields = dict[str, np.ndarray]
Step = tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]


class BatchedRobot(ABC):
    """One v5 robot's ``step`` after the physics: ``before`` reads what the reward needs from the
    state before the step, ``after`` turns the new state into ``(reward (B,), terminated (B,) bool,
    info {key: (B, ...)})``, the single env's info dict batched (same keys)."""

    fields: tuple[str, ...] = ("qpos",)

    def __init__(self, env: MujocoEnv) -> None:
        self.env, self.dt = env, env.dt

    def before(self, fields: Fields) -> np.ndarray:
        return fields["qpos"][:, 0].copy()

    @abstractmethod
    def after(self, before: np.ndarray, fields: Fields, action: np.ndarray) -> Step:
        """Reward, termination and info of the step from ``before`` to ``fields`` (each robot's own rule)."""

    def _velocity(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        return (after - before) / self.dt

    @staticmethod
    def _no_termination(fields: Fields) -> np.ndarray:
        return np.zeros(len(fields["qpos"]), dtype=bool)


def square_sum(values: np.ndarray) -> np.ndarray:
    """``np.sum(np.square(row))`` of every row of ``(B, n)``: on a C-ordered array numpy reduces each row
    as it reduces one vector (pairwise), so the sums are bit-identical (not so on other layouts)."""
    return np.add.reduce(np.square(np.ascontiguousarray(values)), axis=1)  # np.sum without its wrapper


def norms(rows: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(row)`` of each row, one call per copy (bit-identical to the single env)."""
    return np.array([np.linalg.norm(row) for row in rows], dtype=np.float64)


def _healthy_reward(env: MujocoEnv, healthy: np.ndarray) -> np.ndarray:
    return healthy * env._healthy_reward


def _terminated(env: MujocoEnv, healthy: np.ndarray) -> np.ndarray:
    return ~healthy & bool(env._terminate_when_unhealthy)


class HalfCheetah(BatchedRobot):
    def after(self, before: np.ndarray, fields: Fields, action: np.ndarray) -> Step:
        env, x = self.env, fields["qpos"][:, 0].copy()
        x_velocity = self._velocity(before, x)
        forward = env._forward_reward_weight * x_velocity
        ctrl = env._ctrl_cost_weight * square_sum(action)
        info = {"x_position": x, "x_velocity": x_velocity, "reward_forward": forward, "reward_ctrl": -ctrl}
        return forward - ctrl, self._no_termination(fields), info


class Hopper(BatchedRobot):
    """Hopper-v5 and (``whole_state=False``) Walker2d-v5, whose health checks only z and angle."""

    fields = ("qpos", "qvel")
    whole_state = True

    def _healthy(self, fields: Fields) -> np.ndarray:
        env, qpos = self.env, fields["qpos"]
        (min_z, max_z), (min_angle, max_angle) = env._healthy_z_range, env._healthy_angle_range
        z, angle = qpos[:, 1], qpos[:, 2]
        healthy = (min_z < z) & (z < max_z) & (min_angle < angle) & (angle < max_angle)
        if self.whole_state:
            state = np.concatenate((qpos, fields["qvel"]), axis=1)[:, 2:]
            min_state, max_state = env._healthy_state_range
            healthy &= np.all((min_state < state) & (state < max_state), axis=1)
        return healthy

    def after(self, before: np.ndarray, fields: Fields, action: np.ndarray) -> Step:
        env, qpos = self.env, fields["qpos"]
        x = qpos[:, 0].copy()
        x_velocity = self._velocity(before, x)
        healthy = self._healthy(fields)
        forward = env._forward_reward_weight * x_velocity
        survive = _healthy_reward(env, healthy)
        ctrl = env._ctrl_cost_weight * square_sum(action)
        info = {
            "x_position": x,
            "z_distance_from_origin": qpos[:, 1] - env.init_qpos[1],
            "x_velocity": x_velocity,
            "reward_forward": forward,
            "reward_ctrl": -ctrl,
            "reward_survive": survive,
        }
        return (forward + survive) - ctrl, _terminated(env, healthy), info


class Walker2d(Hopper):
    whole_state = False


class Ant(BatchedRobot):
    fields = ("qpos", "qvel", "xpos", "cfrc_ext")

    def __init__(self, env: MujocoEnv) -> None:
        super().__init__(env)
        body = env.data.body(env._main_body).id
        self._xy = slice(3 * body, 3 * body + 2)

    def before(self, fields: Fields) -> np.ndarray:
        return fields["xpos"][:, self._xy].copy()

    def after(self, before: np.ndarray, fields: Fields, action: np.ndarray) -> Step:
        env, qpos = self.env, fields["qpos"]
        velocity = self._velocity(before, fields["xpos"][:, self._xy])
        min_z, max_z = env._healthy_z_range
        finite = np.isfinite(np.concatenate((qpos, fields["qvel"]), axis=1)).all(axis=1)
        healthy = finite & (min_z <= qpos[:, 2]) & (qpos[:, 2] <= max_z)
        forward = velocity[:, 0] * env._forward_reward_weight
        survive = _healthy_reward(env, healthy)
        ctrl = env._ctrl_cost_weight * square_sum(action)
        low, high = env._contact_force_range
        contact = env._contact_cost_weight * square_sum(np.clip(fields["cfrc_ext"], low, high))
        info = {
            "x_position": qpos[:, 0].copy(),
            "y_position": qpos[:, 1].copy(),
            "distance_from_origin": norms(qpos[:, 0:2]),
            "x_velocity": velocity[:, 0],
            "y_velocity": velocity[:, 1],
            "reward_forward": forward,
            "reward_ctrl": -ctrl,
            "reward_contact": -contact,
            "reward_survive": survive,
        }
        return (forward + survive) - (ctrl + contact), _terminated(env, healthy), info


class Swimmer(BatchedRobot):
    def before(self, fields: Fields) -> np.ndarray:
        return fields["qpos"][:, 0:2].copy()

    def after(self, before: np.ndarray, fields: Fields, action: np.ndarray) -> Step:
        env, xy = self.env, fields["qpos"][:, 0:2].copy()
        velocity = self._velocity(before, xy)
        forward = env._forward_reward_weight * velocity[:, 0]
        ctrl = env._ctrl_cost_weight * square_sum(action)
        info = {
            "x_position": xy[:, 0],
            "y_position": xy[:, 1],
            "distance_from_origin": norms(xy),
            "x_velocity": velocity[:, 0],
            "y_velocity": velocity[:, 1],
            "reward_forward": forward,
            "reward_ctrl": -ctrl,
        }
        return forward - ctrl, self._no_termination(fields), info


def _tendon_info(fields: Fields) -> dict[str, np.ndarray]:
    return {"tendon_length": fields["ten_length"].copy(), "tendon_velocity": fields["ten_velocity"].copy()}


class Humanoid(BatchedRobot):
    """Humanoid-v5; the centre of mass is Gymnasium's own ``mass_center``, called per copy."""

    fields = ("qpos", "ctrl", "cfrc_ext", "xipos", "ten_length", "ten_velocity")

    def __init__(self, env: MujocoEnv) -> None:
        super().__init__(env)
        from gymnasium.envs.mujoco.humanoid_v5 import mass_center

        shape = (env.model.nbody, 3)
        self._mass_center = lambda xipos: mass_center(env.model, types.SimpleNamespace(xipos=xipos.reshape(shape)))

    def before(self, fields: Fields) -> np.ndarray:
        return np.array([self._mass_center(row) for row in fields["xipos"]])

    def after(self, before: np.ndarray, fields: Fields, action: np.ndarray) -> Step:
        env, qpos = self.env, fields["qpos"]
        velocity = self._velocity(before, self.before(fields))
        min_z, max_z = env._healthy_z_range
        healthy = (min_z < qpos[:, 2]) & (qpos[:, 2] < max_z)
        forward = env._forward_reward_weight * velocity[:, 0]
        survive = _healthy_reward(env, healthy)
        ctrl = env._ctrl_cost_weight * square_sum(fields["ctrl"])
        contact = np.clip(env._contact_cost_weight * square_sum(fields["cfrc_ext"]), *env._contact_cost_range)
        info = {
            "x_position": qpos[:, 0].copy(),
            "y_position": qpos[:, 1].copy(),
            **_tendon_info(fields),
            "distance_from_origin": norms(qpos[:, 0:2]),
            "x_velocity": velocity[:, 0],
            "y_velocity": velocity[:, 1],
            "reward_survive": survive,
            "reward_forward": forward,
            "reward_ctrl": -ctrl,
            "reward_contact": -contact,
        }
        return (forward + survive) - (ctrl + contact), _terminated(env, healthy), info


class HumanoidStandup(BatchedRobot):
    fields = ("qpos", "ctrl", "cfrc_ext", "ten_length", "ten_velocity")

    def before(self, fields: Fields) -> None:
        return None

    def after(self, before: None, fields: Fields, action: np.ndarray) -> Step:
        env, qpos = self.env, fields["qpos"]
        uph = (qpos[:, 2] - 0) / env.model.opt.timestep
        ctrl = env._ctrl_cost_weight * square_sum(fields["ctrl"])
        impact = np.clip(env._impact_cost_weight * square_sum(fields["cfrc_ext"]), *env._impact_cost_range)
        info = {
            "x_position": qpos[:, 0].copy(),
            "y_position": qpos[:, 1].copy(),
            "z_distance_from_origin": qpos[:, 2] - env.init_qpos[2],
            **_tendon_info(fields),
            "reward_linup": uph,
            "reward_quadctrl": -ctrl,
            "reward_impact": -impact,
        }
        return uph - ctrl - impact + 1, self._no_termination(fields), info


class _BodyDistances(BatchedRobot):
    """Reacher-v5 / Pusher-v5: rewards from distances between bodies (``get_body_com`` = ``xpos``)."""

    fields = ("qpos", "xpos")

    def before(self, fields: Fields) -> None:
        return None

    def _offset(self, fields: Fields, body: str, origin: str) -> np.ndarray:
        a, b = (self.env.data.body(name).id for name in (body, origin))
        xpos = fields["xpos"]
        return xpos[:, 3 * a : 3 * a + 3] - xpos[:, 3 * b : 3 * b + 3]


class Reacher(_BodyDistances):
    def after(self, before: None, fields: Fields, action: np.ndarray) -> Step:
        env = self.env
        dist = -norms(self._offset(fields, "fingertip", "target")) * env._reward_dist_weight
        ctrl = -square_sum(action) * env._reward_control_weight
        return dist + ctrl, self._no_termination(fields), {"reward_dist": dist, "reward_ctrl": ctrl}


class Pusher(_BodyDistances):
    def after(self, before: None, fields: Fields, action: np.ndarray) -> Step:
        env = self.env
        near = -norms(self._offset(fields, "object", "tips_arm")) * env._reward_near_weight
        dist = -norms(self._offset(fields, "object", "goal")) * env._reward_dist_weight
        ctrl = -square_sum(action) * env._reward_control_weight
        info = {"reward_dist": dist, "reward_ctrl": ctrl, "reward_near": near}
        return dist + ctrl + near, self._no_termination(fields), info


class CoupledHalfCheetah(BatchedRobot):
    def before(self, fields: Fields) -> np.ndarray:
        return fields["qpos"][:, self.env._root_x].copy()

    def after(self, before: np.ndarray, fields: Fields, action: np.ndarray) -> Step:
        env, x = self.env, fields["qpos"][:, self.env._root_x]
        velocity = self._velocity(before, x)
        half = action.shape[1] // 2
        ctrl = [env._ctrl_cost_weight * square_sum(part) for part in (action[:, :half], action[:, half:])]
        forward = env._forward_reward_weight * (velocity[:, 0] + velocity[:, 1]) / 2.0
        info = {
            "x_position1": x[:, 0],
            "x_position2": x[:, 1],
            "x_velocity1": velocity[:, 0],
            "x_velocity2": velocity[:, 1],
            "reward_run": forward,
            "reward_ctrl1": ctrl[0],
            "reward_ctrl2": ctrl[1],
        }
        return forward - (ctrl[0] + ctrl[1]) / 2.0, self._no_termination(fields), info


def _robots() -> dict[type, Callable[[MujocoEnv], BatchedRobot]]:
    from gymnasium.envs.mujoco import (
        ant_v5,
        half_cheetah_v5,
        hopper_v5,
        humanoid_v5,
        humanoidstandup_v5,
        pusher_v5,
        reacher_v5,
        swimmer_v5,
        walker2d_v5,
    )

    return {
        half_cheetah_v5.HalfCheetahEnv: HalfCheetah,
        ant_v5.AntEnv: Ant,
        hopper_v5.HopperEnv: Hopper,
        walker2d_v5.Walker2dEnv: Walker2d,
        humanoid_v5.HumanoidEnv: Humanoid,
        humanoidstandup_v5.HumanoidStandupEnv: HumanoidStandup,
        swimmer_v5.SwimmerEnv: Swimmer,
        reacher_v5.ReacherEnv: Reacher,
        pusher_v5.PusherEnv: Pusher,
        CoupledHalfCheetahEnv: CoupledHalfCheetah,
    }


def batched_robot(env: MujocoEnv) -> BatchedRobot:
    """The :class:`BatchedRobot` of a single-agent env (``ValueError`` for envs it does not know)."""
    robot = _robots().get(type(env))
    if robot is None:
        raise ValueError(f"no batched reward for {type(env).__name__}; use make_vec(..., backend='sync')")
    return robot(env)
