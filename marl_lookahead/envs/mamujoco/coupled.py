"""CoupledHalfCheetah: two half cheetahs side by side, torsos joined by an elastic tendon.

The model is Gymnasium's ``half_cheetah.xml`` duplicated (names suffixed ``0`` / ``1``, torsos at
y = -1 and y = +1) plus a spatial tendon between sites ``t0`` and ``t1`` (length range 1.5-3.5,
stiffness 0.1), as in Gymnasium-Robotics. Unlike Gymnasium-Robotics' version it also runs on
MuJoCo >= 3.6, where ``ten_J`` is stored sparse.
"""

from __future__ import annotations

import copy
import os
import xml.etree.ElementTree as ET

import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.spaces import Box
from gymnasium.utils import EzPickle

from marl_lookahead.envs.mamujoco.many_segment import ASSETS
from marl_lookahead.envs.mamujoco.model_xml import render_ready
from marl_lookahead.envs.mamujoco.quantities import ModelIndex, Quantity, QuantityReader
from marl_lookahead.envs.mamujoco.xml_cache import cached_xml

CHEETAH_JOINTS = ("rootx", "rootz", "rooty", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
TENDON_DOF_JOINTS = ("rootx0", "rootz0", "rootx1", "rootz1")


def coupled_xml() -> str:
    """XML text of the coupled model."""
    root = ET.parse(os.path.join(ASSETS, "half_cheetah.xml")).getroot()
    root.set("model", "coupled_half_cheetah")
    world, actuators = root.find("worldbody"), root.find("actuator")
    cheetah, motors = world.find("body[@name='torso']"), list(actuators)
    world.remove(cheetah)
    for motor in motors:
        actuators.remove(motor)
    for i, y in enumerate((-1, 1)):
        twin = copy.deepcopy(cheetah)
        for element in twin.iter():
            if "name" in element.attrib:
                element.set("name", f"{element.get('name')}{i}")
        twin.set("pos", f"0 {y} .7")
        twin.insert(0, ET.Element("site", name=f"t{i}", pos="0 0 0", size="0.1"))
        world.append(twin)
        for motor in motors:
            twin_motor = copy.deepcopy(motor)
            twin_motor.set("name", f"{motor.get('name')}{i}")
            twin_motor.set("joint", f"{motor.get('joint')}{i}")
            actuators.append(twin_motor)
    tendon = ET.Element("tendon")
    spatial = ET.SubElement(
        tendon,
        "spatial",
        name="tendon0",
        width="0.05",
        rgba=".95 .3 .3 1",
        limited="true",
        range="1.5 3.5",
        stiffness="0.1",
    )
    for site in ("t0", "t1"):
        ET.SubElement(spatial, "site", site=site)
    root.insert(list(root).index(actuators), tendon)
    return ET.tostring(root, encoding="unicode")


class CoupledHalfCheetahEnv(MujocoEnv, EzPickle):
    """Single-agent coupled cheetahs: actions ``(12,)`` (cheetah 0's six motors, then cheetah 1's).

    Observation ``(40,)``: qpos of each cheetah without its root x (2 x 8), all qvel (18), the tendon
    Jacobian at the root x/z dofs of both cheetahs (4), tendon length and velocity (2).
    Reward: mean forward velocity of the two torsos minus the mean control cost
    (``ctrl_cost_weight * sum(a_i^2)`` per cheetah); it never terminates.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 20}

    def __init__(
        self,
        frame_skip: int = 5,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        reset_noise_scale: float = 0.1,
        default_camera_config: dict[str, float] | None = None,
        **kwargs,
    ):
        EzPickle.__init__(
            self,
            frame_skip,
            forward_reward_weight,
            ctrl_cost_weight,
            reset_noise_scale,
            default_camera_config,
            **kwargs,
        )
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._reset_noise_scale = reset_noise_scale
        MujocoEnv.__init__(
            self,
            cached_xml("coupled_half_cheetah", coupled_xml(), build=render_ready),
            frame_skip,
            observation_space=None,
            default_camera_config=default_camera_config or {"distance": 4.0},
            **kwargs,
        )
        index = ModelIndex(self.model)
        self._root_x = [index.qpos("rootx0")[0], index.qpos("rootx1")[0]]
        self.observation_quantities = self._layout(index)
        self._reader = QuantityReader(self.observation_quantities)
        self.observation_space = Box(-np.inf, np.inf, (len(self.observation_quantities),), np.float64)

    def _layout(self, index: ModelIndex) -> list[Quantity]:
        """The observation as quantities (the single source of both ``_get_obs`` and the gathers)."""
        positions = [f"{joint}{i}" for i in (0, 1) for joint in CHEETAH_JOINTS if joint != "rootx"]
        columns = [index.dofs(joint)[0] for joint in TENDON_DOF_JOINTS]
        return (
            [Quantity("qpos", index.qpos(joint)[0]) for joint in positions]
            + [Quantity("qvel", a) for a in range(self.model.nv)]
            + [Quantity("ten_J", column) for column in columns]
            + [Quantity("ten_length", 0), Quantity("ten_velocity", 0)]
        )

    def _get_obs(self) -> np.ndarray:
        return self._reader.read(self.model, self.data)

    def step(self, action: np.ndarray):
        x_before = self.data.qpos[self._root_x].copy()
        self.do_simulation(action, self.frame_skip)
        x_velocity = (self.data.qpos[self._root_x] - x_before) / self.dt
        half = len(action) // 2
        ctrl_costs = [self._ctrl_cost_weight * float(np.square(part).sum()) for part in (action[:half], action[half:])]
        forward_reward = self._forward_reward_weight * (x_velocity[0] + x_velocity[1]) / 2.0
        reward = forward_reward - (ctrl_costs[0] + ctrl_costs[1]) / 2.0
        info = {
            "x_position1": self.data.qpos[self._root_x[0]],
            "x_position2": self.data.qpos[self._root_x[1]],
            "x_velocity1": x_velocity[0],
            "x_velocity2": x_velocity[1],
            "reward_run": forward_reward,
            "reward_ctrl1": ctrl_costs[0],
            "reward_ctrl2": ctrl_costs[1],
        }
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, False, False, info

    def reset_model(self) -> np.ndarray:
        noise = self._reset_noise_scale
        qpos = self.init_qpos + self.np_random.uniform(-noise, noise, size=self.model.nq)
        qvel = self.init_qvel + noise * self.np_random.standard_normal(self.model.nv)
        self.set_state(qpos, qvel)
        return self._get_obs()
