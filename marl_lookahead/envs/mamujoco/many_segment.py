"""MuJoCo models of the FACMAC many-segment robots, generated from Gymnasium's own assets.

``ManySegmentSwimmer``: Gymnasium's swimmer head followed by ``n`` hinged segments ``rot0..rot{n-1}``.
``ManySegmentAnt``: ``n`` torsos rigidly chained along -x, each with two legs (hip ``hip{1,2}_s``,
ankle ``ankle{1,2}_s``); only the first torso has the free joint ``root``. Both match the models of
Gymnasium-Robotics' templates (same bodies, joints, geoms and options, in the same order).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import gymnasium.envs.mujoco

from marl_lookahead.envs.mamujoco.xml_cache import cached_xml

ASSETS = os.path.join(os.path.dirname(gymnasium.envs.mujoco.__file__), "assets")

# (aux offset, leg vector, ankle axis, ankle range in degrees) of the two legs of a segment.
_FIRST_SEGMENT_LEGS = (
    ((0.2, 0.2), (0.2, 0.2), "-1 1 0", "30 70"),
    ((0.2, -0.2), (0.2, -0.2), "1 1 0", "30 70"),
)
_LATER_SEGMENT_LEGS = (
    ((0.0, 0.2), (-0.2, 0.2), "1 1 0", "-70 -30"),
    ((0.0, -0.2), (-0.2, -0.2), "-1 1 0", "-70 -30"),
)


def swimmer_xml_path(n_segments: int) -> str:
    """Path of the cached ManySegmentSwimmer model with ``n_segments`` actuated segments."""
    return cached_xml(f"many_segment_swimmer_{n_segments}", swimmer_xml(n_segments))


def ant_xml_path(n_segments: int) -> str:
    """Path of the cached ManySegmentAnt model with ``n_segments`` two-legged segments."""
    return cached_xml(f"many_segment_ant_{n_segments}", ant_xml(n_segments))


def swimmer_xml(n_segments: int) -> str:
    """XML text of a swimmer with ``n_segments`` segments; interior joint axes alternate in sign."""
    root = _gymnasium_model("swimmer.xml", "many_segment_swimmer")
    torso = root.find("worldbody/body[@name='torso']")
    torso.remove(torso.find("body"))
    actuators = root.find("actuator")
    parent, position = torso, "0.5 0 0"
    for i in range(n_segments):
        last = i == n_segments - 1
        sign = 1 if i == 0 or last else (-1) ** (i + 1)
        body = ET.SubElement(parent, "body", name="back" if last and i else f"mid{i}", pos=position)
        ET.SubElement(body, "geom", density="1000", fromto="0 0 0 -1 0 0", size="0.1", type="capsule")
        ET.SubElement(
            body,
            "joint",
            axis=f"0 0 {sign}",
            limited="true",
            name=f"rot{i}",
            pos="0 0 0",
            range="-100 100",
            type="hinge",
        )
        ET.SubElement(actuators, "motor", ctrllimited="true", ctrlrange="-1 1", gear="150.0", joint=f"rot{i}")
        parent, position = body, "-1 0 0"
    return ET.tostring(root, encoding="unicode")


def ant_xml(n_segments: int) -> str:
    """XML text of an ant with ``n_segments`` segments (bodies per segment: torso, 2 x (leg, aux, foot))."""
    root = _gymnasium_model("ant.xml", "many_segment_ant")
    root.remove(root.find("custom"))  # the single ant's init_qpos does not fit this model
    world = root.find("worldbody")
    world.remove(world.find("body"))
    actuators = root.find("actuator")
    parent = world
    for s in range(n_segments):
        if s == 0:
            torso = ET.SubElement(world, "body", name="torso_0", pos="0 0 0.75")
            ET.SubElement(torso, "camera", name="track", mode="trackcom", pos="0 -3 0.3", xyaxes="1 0 0 0 0 1")
            ET.SubElement(
                torso,
                "joint",
                armature="0",
                damping="0",
                limited="false",
                margin="0.01",
                name="root",
                pos="0 0 0",
                type="free",
            )
        else:
            torso = ET.SubElement(parent, "body", name=f"torso_{s}", pos="-1 0 0")
            ET.SubElement(torso, "geom", density="100", fromto="1 0 0 0 0 0", size="0.1", type="capsule")
        legs = _FIRST_SEGMENT_LEGS if s == 0 else _LATER_SEGMENT_LEGS
        for leg, (aux, vector, ankle_axis, ankle_range) in enumerate(legs, start=1):
            _add_leg(torso, f"{leg}_{s}", aux, vector, ankle_axis, ankle_range)
            for joint in (f"hip{leg}_{s}", f"ankle{leg}_{s}"):
                ET.SubElement(actuators, "motor", ctrllimited="true", ctrlrange="-1.0 1.0", joint=joint, gear="150")
        parent = torso
    return ET.tostring(root, encoding="unicode")


def _add_leg(torso: ET.Element, suffix: str, aux: tuple, vector: tuple, ankle_axis: str, ankle_range: str) -> None:
    """A leg: a strut to the hip, a hinged thigh along ``vector``, then a hinged foot twice as long."""

    def point(xy: tuple, scale: float = 1.0) -> str:
        return f"{xy[0] * scale:g} {xy[1] * scale:g} 0"

    leg = ET.SubElement(torso, "body", name=f"leg{suffix}", pos="0 0 0")
    ET.SubElement(leg, "geom", fromto=f"0 0 0 {point(aux)}", size="0.08", type="capsule")
    hip = ET.SubElement(leg, "body", name=f"aux{suffix}", pos=point(aux))
    ET.SubElement(hip, "joint", axis="0 0 1", name=f"hip{suffix}", pos="0 0 0", range="-30 30", type="hinge")
    ET.SubElement(hip, "geom", fromto=f"0 0 0 {point(vector)}", size="0.08", type="capsule")
    foot = ET.SubElement(hip, "body", name=f"foot{suffix}", pos=point(vector))
    ET.SubElement(foot, "joint", axis=ankle_axis, name=f"ankle{suffix}", pos="0 0 0", range=ankle_range, type="hinge")
    ET.SubElement(foot, "geom", fromto=f"0 0 0 {point(vector, 2.0)}", size="0.08", type="capsule")


def _gymnasium_model(filename: str, model_name: str) -> ET.Element:
    """Root element of a Gymnasium MuJoCo asset with its actuators removed."""
    root = ET.parse(os.path.join(ASSETS, filename)).getroot()
    root.set("model", model_name)
    actuators = root.find("actuator")
    for motor in list(actuators):
        actuators.remove(motor)
    return root
