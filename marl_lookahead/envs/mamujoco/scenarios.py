"""The MA-MuJoCo scenarios: joint graphs, agent partitions and default categories of each robot.

Node labels are the MuJoCo joint names (or body names for Pusher's global nodes); everything is
bound to ``MjData`` addresses by name when an env is built, so an agent always reads the joint it
actuates. Within one observation depth, nodes appear in the scenario's ``order`` (alphabetical by
default). The partitions shared with Gymnasium-Robotics ``mamujoco_v1`` are its own; the extra
splits of the HAPPO papers (HalfCheetah 3x2, Ant 8x1, Walker2d 3x2 / 6x1, Humanoid 17x1) use
HARL's joint groups.

Against ``mamujoco_v1`` (default categories, any seed, in-range actions; out-of-range ones we clip):
- identical observations, rewards, terminations and states (``state()[:base_state_size]``) for
  HalfCheetah 2x3/6x1, Ant 2x4/2x4d/4x2, Hopper 3x1, Walker2d 2x3, Humanoid and HumanoidStandup 9|8
  (upstream mislabels two abdomen nodes, see :func:`_humanoid`, yet reads the same values in the
  same order), Swimmer 2x1, Reacher 2x1 and ManySegmentSwimmer NxK;
- Pusher 3p: agent_0's shoulder pan and lift entries come in a fixed order; upstream labels both
  joints "r_wrist_roll_joint" and sorts them out of a set, so its order varies between runs;
- ManySegmentAnt and CoupledHalfCheetah are wrong upstream and fixed here (see their builders);
- unknown category names raise here (upstream ignores them); ``agent_obsk=None`` is not supported
  (use ``obs_mode="global"``).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from marl_lookahead.envs.mamujoco import health, layouts, many_segment, model_xml
from marl_lookahead.envs.mamujoco.coupled import CHEETAH_JOINTS, TENDON_DOF_JOINTS, CoupledHalfCheetahEnv
from marl_lookahead.envs.mamujoco.graph import Custom, Node
from marl_lookahead.envs.mamujoco.quantities import ModelIndex, Quantity

EnvFactory = Callable[..., tuple[MujocoEnv, int]]
Layout = Callable[[MujocoEnv, ModelIndex], list[Quantity]]
Rule = Callable[[MujocoEnv, Sequence[Quantity]], "health.HealthRule | None"]

DEFAULT_MAX_EPISODE_STEPS = 1000
_UNIT = (-1.0, 1.0)
# Hopper-v5 and Walker2d-v5 clip the velocities in their observations to [-10, 10].
_CLIPPED_VELOCITY_LAYOUT = functools.partial(layouts.structured_layout, qvel_clip=(-10.0, 10.0))


@dataclass(frozen=True)
class Scenario:
    """One robot split into agents.

    ``nodes``: actuated joints; ``edges``: hyperedges of labels; ``globals``: nodes every agent sees;
    ``partitions``: agent_conf -> per-agent node labels (an agent's action order);
    ``local_categories``: default categories per depth (the last repeats); ``extra_categories``:
    scenario-specific category names; ``clips``: bounds applied to a category's quantities;
    ``make_env(render_mode, **kwargs) -> (unwrapped v5 env, default max episode steps)``;
    ``layout``: quantities of the env's observation; ``rule``: its termination rule or None.
    """

    name: str
    nodes: tuple[Node, ...]
    edges: tuple[tuple[str, ...], ...]
    globals: tuple[Node, ...]
    partitions: Mapping[str, tuple[tuple[str, ...], ...]]
    make_env: EnvFactory
    layout: Layout = layouts.structured_layout
    rule: Rule | None = None
    local_categories: tuple[tuple[str, ...], ...] = (("qpos", "qvel"), ("qpos",))
    extra_categories: tuple[str, ...] = ()
    clips: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    order: tuple[str, ...] | None = None

    @property
    def node_order(self) -> dict[str, int]:
        """Label -> position in the observation order of nodes within one depth."""
        labels = self.order or sorted(node.label for node in self.nodes + self.globals)
        return {label: i for i, label in enumerate(labels)}


# --- custom categories -------------------------------------------------------------------------


def _hidden(index: ModelIndex) -> list[Quantity]:
    return []


def _velocities(*joints: str) -> Custom:
    return lambda index: [Quantity("qvel", a) for joint in joints for a in index.dofs(joint)]


def _sin_cos(joint: str) -> Custom:
    return lambda index: [Quantity("qpos", index.qpos(joint)[0], fn=fn) for fn in ("sin", "cos")]


def _body_position(body: str) -> Custom:
    return lambda index: [Quantity("xpos", 3 * index.body_id(body) + j) for j in range(3)]


def _body_offset(body: str, origin: str) -> Custom:
    def quantities(index: ModelIndex) -> list[Quantity]:
        a, b = index.body_id(body), index.body_id(origin)
        return [Quantity("xpos", 3 * a + j, minus=3 * b + j) for j in range(3)]

    return quantities


def _tendon(field_name: str) -> Custom:
    if field_name == "ten_J":
        return lambda index: [Quantity("ten_J", index.dofs(joint)[0]) for joint in TENDON_DOF_JOINTS]
    return lambda index: [Quantity(field_name, 0)]


def _planar_root(suffix: str = "", order: str = "xzy") -> tuple[Node, ...]:
    """Global nodes of a planar robot's root; the x position is never observed."""
    nodes = {
        "x": Node(f"rootx{suffix}", f"rootx{suffix}", custom={"qpos": _hidden}),
        "z": Node(f"rootz{suffix}", f"rootz{suffix}"),
        "y": Node(f"rooty{suffix}", f"rooty{suffix}"),
    }
    return tuple(nodes[axis] for axis in order)


def _chain(labels: Sequence[str]) -> tuple[tuple[str, str], ...]:
    return tuple(zip(labels[:-1], labels[1:]))


def _singletons(labels: Sequence[str]) -> tuple[tuple[str, ...], ...]:
    return tuple((label,) for label in labels)


# --- env factories ------------------------------------------------------------------------------


def _gymnasium(env_id: str, **fixed: Any) -> EnvFactory:
    def make(render_mode: str | None = None, **kwargs: Any) -> tuple[MujocoEnv, int]:
        env = gymnasium.make(env_id, render_mode=render_mode, disable_env_checker=True, **fixed, **kwargs)
        return env.unwrapped, gymnasium.spec(env_id).max_episode_steps or DEFAULT_MAX_EPISODE_STEPS

    return make


def _half_cheetah(render_mode: str | None = None, **kwargs: Any) -> tuple[MujocoEnv, int]:
    """Gymnasium's HalfCheetah-v5 on its own model rewritten by :func:`model_xml.render_ready` (no
    deprecated ``settotalmass``, a floor under the whole episode; the same physics)."""
    kwargs.setdefault("xml_file", model_xml.half_cheetah_xml_path())
    return _gymnasium("HalfCheetah-v5")(render_mode=render_mode, **kwargs)


def _coupled(render_mode: str | None = None, **kwargs: Any) -> tuple[MujocoEnv, int]:
    return CoupledHalfCheetahEnv(render_mode=render_mode, **kwargs), DEFAULT_MAX_EPISODE_STEPS


# --- fixed scenarios ----------------------------------------------------------------------------

_CHEETAH_LEG_JOINTS = CHEETAH_JOINTS[3:]  # bthigh, bshin, bfoot, fthigh, fshin, ffoot
_CHEETAH_EDGES = (
    ("bfoot", "bshin"),
    ("bshin", "bthigh"),
    ("bthigh", "fthigh"),
    ("fthigh", "fshin"),
    ("fshin", "ffoot"),
)

HALF_CHEETAH = Scenario(
    name="HalfCheetah",
    nodes=tuple(Node(j, j) for j in _CHEETAH_LEG_JOINTS),
    edges=_CHEETAH_EDGES,
    globals=_planar_root(),
    partitions={
        "2x3": (("bthigh", "bshin", "bfoot"), ("fthigh", "fshin", "ffoot")),
        "6x1": _singletons(_CHEETAH_LEG_JOINTS),
        "3x2": (("bshin", "bfoot"), ("bthigh", "ffoot"), ("fthigh", "fshin")),
    },
    make_env=_half_cheetah,
)

_ANT_BODIES = {  # mamujoco_v1's bodies per joint (the ankle bodies have no names)
    "hip_1": ("torso", "front_left_leg"),
    "ankle_1": ("front_left_leg", "aux_1", 4),
    "hip_2": ("torso", "front_right_leg"),
    "ankle_2": ("front_right_leg", "aux_2", 7),
    "hip_3": ("torso", "back_leg"),
    "ankle_3": ("back_leg", "aux_3", 10),
    "hip_4": ("torso", "right_back_leg"),
    "ankle_4": ("right_back_leg", "aux_4", 13),
}
# mamujoco_v1 clips every per-body quantity of the ant legs to [-1, 1].
_ANT_CLIPS = {"cinert": _UNIT, "cvel": _UNIT, "cfrc_ext": _UNIT}
_ANT_CATEGORIES = (("qpos", "qvel", "cfrc_ext"), ("qpos",))

ANT = Scenario(
    name="Ant",
    nodes=tuple(Node(j, j, bodies) for j, bodies in _ANT_BODIES.items()),
    edges=(
        ("ankle_4", "hip_4"),
        ("ankle_1", "hip_1"),
        ("ankle_2", "hip_2"),
        ("ankle_3", "hip_3"),
        ("hip_4", "hip_1", "hip_2", "hip_3"),
    ),
    globals=(Node("root", "root"),),
    partitions={
        "2x4": (("hip_1", "ankle_1", "hip_2", "ankle_2"), ("hip_3", "ankle_3", "hip_4", "ankle_4")),
        "2x4d": (("hip_1", "ankle_1", "hip_4", "ankle_4"), ("hip_2", "ankle_2", "hip_3", "ankle_3")),
        "4x2": tuple((f"hip_{i}", f"ankle_{i}") for i in range(1, 5)),
        "8x1": _singletons([f"{part}_{i}" for i in range(1, 5) for part in ("hip", "ankle")]),
    },
    make_env=_gymnasium("Ant-v5"),
    rule=health.ant_rule,
    local_categories=_ANT_CATEGORIES,
    clips=_ANT_CLIPS,
)

HOPPER = Scenario(
    name="Hopper",
    nodes=tuple(Node(j, j) for j in ("thigh_joint", "leg_joint", "foot_joint")),
    edges=(("foot_joint", "leg_joint"), ("leg_joint", "thigh_joint")),
    globals=_planar_root(),
    partitions={"3x1": _singletons(("thigh_joint", "leg_joint", "foot_joint"))},
    make_env=_gymnasium("Hopper-v5"),
    layout=_CLIPPED_VELOCITY_LAYOUT,
    rule=health.hopper_rule,
    clips={"qvel": (-10.0, 10.0)},  # mamujoco_v1 observes Hopper's velocities clipped, like Hopper-v5
)

_WALKER_JOINTS = ("thigh_joint", "leg_joint", "foot_joint", "thigh_left_joint", "leg_left_joint", "foot_left_joint")

WALKER2D = Scenario(
    name="Walker2d",
    nodes=tuple(Node(j, j) for j in _WALKER_JOINTS),
    edges=(
        ("foot_joint", "leg_joint"),
        ("leg_joint", "thigh_joint"),
        ("foot_left_joint", "leg_left_joint"),
        ("leg_left_joint", "thigh_left_joint"),
        ("thigh_joint", "thigh_left_joint"),
    ),
    globals=_planar_root(),
    partitions={
        "2x3": (("foot_joint", "leg_joint", "thigh_joint"), ("foot_left_joint", "leg_left_joint", "thigh_left_joint")),
        "3x2": (
            ("foot_joint", "leg_joint"),
            ("thigh_joint", "foot_left_joint"),
            ("leg_left_joint", "thigh_left_joint"),
        ),
        "6x1": _singletons(
            ("foot_joint", "leg_joint", "thigh_joint", "foot_left_joint", "leg_left_joint", "thigh_left_joint")
        ),
    },
    make_env=_gymnasium("Walker2d-v5"),
    layout=_CLIPPED_VELOCITY_LAYOUT,  # while mamujoco_v1 observes Walker2d's raw velocities
    rule=health.walker_rule,
)

_HUMANOID_BODIES = {
    "abdomen_y": ("torso", "lwaist", "pelvis"),
    "abdomen_z": ("torso", "lwaist", "pelvis"),
    "abdomen_x": ("pelvis", "right_thigh", "left_thigh"),
    "right_hip_x": ("right_thigh", "right_shin"),
    "right_hip_z": ("right_thigh", "right_shin"),
    "right_hip_y": ("right_thigh", "right_shin"),
    "right_knee": ("right_shin", "right_foot"),
    "left_hip_x": ("left_thigh", "left_shin"),
    "left_hip_z": ("left_thigh", "left_shin"),
    "left_hip_y": ("left_thigh", "left_shin"),
    "left_knee": ("left_shin", "left_foot"),
    "right_shoulder1": ("torso", "right_upper_arm", "right_lower_arm"),
    "right_shoulder2": ("torso", "right_upper_arm", "right_lower_arm"),
    "right_elbow": ("right_lower_arm",),
    "left_shoulder1": ("torso", "left_upper_arm", "left_lower_arm"),
    "left_shoulder2": ("torso", "left_upper_arm", "left_lower_arm"),
    "left_elbow": ("left_lower_arm",),
}
_ABDOMEN = ("abdomen_x", "abdomen_y", "abdomen_z")
_UPPER_BODY = _ABDOMEN + (
    "right_shoulder1",
    "right_shoulder2",
    "right_elbow",
    "left_shoulder1",
    "left_shoulder2",
    "left_elbow",
)
_LOWER_BODY = (
    "right_hip_x",
    "right_hip_y",
    "right_hip_z",
    "right_knee",
    "left_hip_x",
    "left_hip_y",
    "left_hip_z",
    "left_knee",
)


def _humanoid(name: str, env_id: str, rule: Rule | None) -> Scenario:
    """Humanoid / HumanoidStandup. mamujoco_v1 names its abdomen nodes after the wrong joints
    (its "abdomen_y" reads joint abdomen_z and vice versa); we bind them to the right joints and
    order abdomen_z before abdomen_y, which gives the same observation vectors for 9|8 and a correct
    one for 17x1, where the two joints belong to different agents."""
    return Scenario(
        name=name,
        nodes=tuple(Node(j, j, bodies) for j, bodies in _HUMANOID_BODIES.items()),
        edges=(
            _ABDOMEN,
            ("right_hip_x", "right_hip_y", "right_hip_z"),
            ("left_hip_x", "left_hip_y", "left_hip_z"),
            ("left_elbow", "left_shoulder1", "left_shoulder2"),
            ("right_elbow", "right_shoulder1", "right_shoulder2"),
            ("left_knee", "left_hip_x", "left_hip_y", "left_hip_z"),
            ("right_knee", "right_hip_x", "right_hip_y", "right_hip_z"),
            ("left_shoulder1", "left_shoulder2") + _ABDOMEN,
            ("right_shoulder1", "right_shoulder2") + _ABDOMEN,
            _ABDOMEN + ("left_hip_x", "left_hip_y", "left_hip_z"),
            _ABDOMEN + ("right_hip_x", "right_hip_y", "right_hip_z"),
        ),
        globals=(Node("root", "root"),),
        partitions={"9|8": (_UPPER_BODY, _LOWER_BODY), "17x1": _singletons(_UPPER_BODY + _LOWER_BODY)},
        make_env=_gymnasium(env_id),
        rule=rule,
        local_categories=(("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext"), ("qpos",)),
        order=("abdomen_x", "abdomen_z", "abdomen_y")
        + tuple(sorted(set(_HUMANOID_BODIES) - set(_ABDOMEN)))
        + ("root",),
    )


HUMANOID = _humanoid("Humanoid", "Humanoid-v5", health.humanoid_rule)
HUMANOID_STANDUP = _humanoid("HumanoidStandup", "HumanoidStandup-v5", None)

SWIMMER = Scenario(
    name="Swimmer",
    # mamujoco_v1 splits the root's x and y velocities between the two joints' agents.
    nodes=(
        Node("motor1_rot", "motor1_rot", custom={"qvel": _velocities("slider1", "motor1_rot")}),
        Node("motor2_rot", "motor2_rot", custom={"qvel": _velocities("slider2", "motor2_rot")}),
    ),
    edges=(("motor1_rot", "motor2_rot"),),
    globals=(Node("free_body_rot", "free_body_rot"),),
    partitions={"2x1": (("motor1_rot",), ("motor2_rot",))},
    make_env=_gymnasium("Swimmer-v5"),
)

REACHER = Scenario(
    name="Reacher",
    nodes=(
        Node("joint0", "joint0", ("body0", "body1"), custom={"qpos": _sin_cos("joint0")}),
        Node(
            "joint1",
            "joint1",
            ("body1", "fingertip"),
            custom={"qpos": _sin_cos("joint1"), "fingertip_dist": _body_offset("fingertip", "target")},
        ),
    ),
    edges=(("joint0", "joint1"),),
    globals=(
        Node("target_x", "target_x", custom={"qvel": _hidden}),
        Node("target_y", "target_y", custom={"qvel": _hidden}),
    ),
    partitions={"2x1": (("joint0",), ("joint1",))},
    make_env=_gymnasium("Reacher-v5"),
    layout=layouts.reacher_layout,
    local_categories=(("qpos", "qvel", "fingertip_dist"), ("qpos",)),
    extra_categories=("fingertip_dist",),
)

_PUSHER_JOINTS = (
    "r_shoulder_pan_joint",
    "r_shoulder_lift_joint",
    "r_upper_arm_roll_joint",
    "r_elbow_flex_joint",
    "r_forearm_roll_joint",
    "r_wrist_flex_joint",
    "r_wrist_roll_joint",
)

PUSHER = Scenario(
    name="Pusher",
    nodes=tuple(Node(j, j) for j in _PUSHER_JOINTS),
    edges=_chain(_PUSHER_JOINTS),
    globals=tuple(
        Node(body, custom={"qpos": _body_position(body), "qvel": _hidden}) for body in ("tips_arm", "object", "goal")
    ),
    partitions={"3p": (_PUSHER_JOINTS[:3], _PUSHER_JOINTS[3:4], _PUSHER_JOINTS[4:])},
    make_env=_gymnasium("Pusher-v5"),
    layout=layouts.pusher_layout,
    # mamujoco_v1 labels both shoulder joints "r_wrist_roll_joint"; this order reproduces its sort.
    order=(
        "r_elbow_flex_joint",
        "r_forearm_roll_joint",
        "r_upper_arm_roll_joint",
        "r_wrist_flex_joint",
        "r_shoulder_pan_joint",
        "r_shoulder_lift_joint",
        "r_wrist_roll_joint",
        "tips_arm",
        "object",
        "goal",
    ),
)

_TENDON = {name: _tendon(name) for name in ("ten_J", "ten_length", "ten_velocity")}

COUPLED_HALF_CHEETAH = Scenario(
    name="CoupledHalfCheetah",
    nodes=tuple(
        Node(f"{j}{i}", f"{j}{i}", custom=_TENDON if j == "bthigh" else {}) for i in (0, 1) for j in _CHEETAH_LEG_JOINTS
    ),
    edges=tuple((f"{a}{i}", f"{b}{i}") for i in (0, 1) for a, b in _CHEETAH_EDGES),
    globals=_planar_root("0", "xyz") + _planar_root("1", "xyz"),
    partitions={"1p1": tuple(tuple(f"{j}{i}" for j in _CHEETAH_LEG_JOINTS) for i in (0, 1))},
    make_env=_coupled,
    layout=layouts.own_layout,
    local_categories=(("qpos", "qvel", "ten_J", "ten_length", "ten_velocity"), ("qpos",)),
    extra_categories=tuple(_TENDON),
)

FIXED_SCENARIOS = {
    s.name: s
    for s in (
        HALF_CHEETAH,
        ANT,
        HOPPER,
        WALKER2D,
        HUMANOID,
        HUMANOID_STANDUP,
        SWIMMER,
        REACHER,
        PUSHER,
        COUPLED_HALF_CHEETAH,
    )
}

# --- many-segment scenarios ---------------------------------------------------------------------


def many_segment_swimmer(n_agents: int, segments_per_agent: int) -> Scenario:
    """A swimmer of ``n_agents * segments_per_agent`` segments, consecutive segments per agent."""
    joints = [f"rot{i}" for i in range(n_agents * segments_per_agent)]
    path = many_segment.swimmer_xml_path(len(joints))
    return Scenario(
        name="ManySegmentSwimmer",
        nodes=tuple(Node(j, j) for j in joints),
        edges=_chain(joints),
        globals=(),
        partitions={f"{n_agents}x{segments_per_agent}": _groups(joints, segments_per_agent)},
        make_env=_gymnasium("Swimmer-v5", xml_file=path),
    )


def many_segment_ant(n_agents: int, segments_per_agent: int) -> Scenario:
    """An ant of ``n_agents * segments_per_agent`` two-legged segments, consecutive segments per agent.

    Unlike mamujoco_v1 (whose nodes read qpos/qvel of the wrong segment and whose cross-segment
    hyperedges hold copies of the previous segment's hips, so agents re-observe themselves), each
    node reads its own joint and the hips of neighbouring segments are joined by one hyperedge.
    """
    n_segments = n_agents * segments_per_agent
    nodes, edges = [], []
    for s in range(n_segments):
        for leg in (1, 2):
            nodes += [
                Node(f"hip{leg}_{s}", f"hip{leg}_{s}", (f"torso_{s}", f"leg{leg}_{s}")),
                Node(f"ankle{leg}_{s}", f"ankle{leg}_{s}", (f"leg{leg}_{s}", f"aux{leg}_{s}", f"foot{leg}_{s}")),
            ]
            edges.append((f"ankle{leg}_{s}", f"hip{leg}_{s}"))
        edges.append((f"hip1_{s}", f"hip2_{s}"))
        if s:
            edges.append((f"hip1_{s - 1}", f"hip2_{s - 1}", f"hip1_{s}", f"hip2_{s}"))
    labels = [node.label for node in nodes]
    return Scenario(
        name="ManySegmentAnt",
        nodes=tuple(nodes),
        edges=tuple(edges),
        globals=(Node("root", "root"),),
        partitions={f"{n_agents}x{segments_per_agent}": _groups(labels, 4 * segments_per_agent)},
        make_env=_gymnasium("Ant-v5", xml_file=many_segment.ant_xml_path(n_segments)),
        rule=health.ant_rule,
        local_categories=_ANT_CATEGORIES,
        clips=_ANT_CLIPS,
    )


def _groups(labels: Sequence[str], size: int) -> tuple[tuple[str, ...], ...]:
    return tuple(tuple(labels[i : i + size]) for i in range(0, len(labels), size))


MANY_SEGMENT_SCENARIOS: dict[str, Callable[[int, int], Scenario]] = {
    "ManySegmentSwimmer": many_segment_swimmer,
    "ManySegmentAnt": many_segment_ant,
}

# --- lookup -------------------------------------------------------------------------------------

#: scenario -> agent_confs: every fixed conf; for the ManySegment robots (any "NxK") a few examples.
SCENARIOS: dict[str, tuple[str, ...]] = {
    **{name: tuple(s.partitions) for name, s in FIXED_SCENARIOS.items()},
    "ManySegmentSwimmer": ("4x2", "10x2"),
    "ManySegmentAnt": ("2x3", "4x2"),
}

#: (scenario, agent_conf) pairs published by the registry as ``mamujoco/{scenario}-{conf}-v0``.
REGISTERED_CONFS: list[tuple[str, str]] = [(s, conf) for s, confs in SCENARIOS.items() for conf in confs]

_N_BY_K = re.compile(r"^([1-9][0-9]*)x([1-9][0-9]*)$")


def build_scenario(scenario: str, agent_conf: str | None, custom_partition: bool = False) -> Scenario:
    """The :class:`Scenario` for a name and agent_conf; ValueError listing the valid ones otherwise.

    With ``custom_partition`` a fixed scenario's agent_conf is not checked (it may be None); the
    ManySegment robots always need one, since it sets their size."""
    if not isinstance(scenario, str) or scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; valid scenarios: {', '.join(SCENARIOS)}")
    if scenario in MANY_SEGMENT_SCENARIOS:
        match = _N_BY_K.match(agent_conf) if isinstance(agent_conf, str) else None
        if match is None:
            raise ValueError(
                f"agent_conf for {scenario} must be 'NxK' (N agents with K segments each, N, K >= 1, "
                f"e.g. {' or '.join(map(repr, SCENARIOS[scenario]))}), got {agent_conf!r}"
            )
        return MANY_SEGMENT_SCENARIOS[scenario](int(match.group(1)), int(match.group(2)))
    spec = FIXED_SCENARIOS[scenario]
    if not custom_partition and agent_conf not in spec.partitions:
        raise ValueError(
            f"unknown agent_conf {agent_conf!r} for {scenario}; valid agent_confs: {', '.join(spec.partitions)}"
        )
    return spec
