"""Rewrites of Gymnasium's MuJoCo XML that compile without warnings and render well, physics unchanged.

- :func:`explicit_inertials`: the compiler's ``settotalmass`` (deprecated in MuJoCo 4, which warns on
  every compile) replaced by what it sets: each body's mass, diagonal inertia and inertial frame,
  written out as MuJoCo computes them with the attribute.
- :func:`large_floor`: the ``floor`` plane drawn over a larger area (collisions with a plane do not
  depend on its size), so a fast robot stays on a checkered floor in videos.

Both keep every number of the compiled model that the simulation reads bit for bit (tested).
"""

from __future__ import annotations

import contextlib
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterator

import mujoco

from marl_lookahead.envs.mamujoco.many_segment import ASSETS
from marl_lookahead.envs.mamujoco.xml_cache import cached_xml

FLOOR_HALF_SIZE = 1000.0  # metres: a HalfCheetah at 6 m/s covers 300 m in a 1000-step episode


def explicit_inertials(text: str) -> str:
    """``text`` with ``<compiler settotalmass=...>`` replaced by an ``<inertial>`` per body (mass,
    ``diaginertia``, ``pos``, ``quat``, each as compiled with the attribute) and
    ``inertiafromgeom="auto"``, so that MuJoCo uses them; text without the attribute is returned as is."""
    root = ET.fromstring(text)
    compiler = root.find("compiler")
    if compiler is None or "settotalmass" not in compiler.attrib:
        return text
    with _muted_mujoco_warnings():  # compiling the original once is the reference for what it sets
        model = mujoco.MjModel.from_xml_string(text)
    del compiler.attrib["settotalmass"]
    compiler.set("inertiafromgeom", "auto")
    for body_id, body in enumerate(_bodies(root), start=1):  # body 0 is the world
        if body.get("name") not in (None, model.body(body_id).name):
            raise ValueError(f"body {body_id} of the compiled model is not {body.get('name')!r}")
        if model.body_mass[body_id] > 0:
            inertial = ET.Element(
                "inertial",
                pos=_numbers(model.body_ipos[body_id]),
                quat=_numbers(model.body_iquat[body_id]),
                mass=repr(float(model.body_mass[body_id])),
                diaginertia=_numbers(model.body_inertia[body_id]),
            )
            body.insert(0, inertial)
    return ET.tostring(root, encoding="unicode")


def large_floor(text: str, half_size: float = FLOOR_HALF_SIZE) -> str:
    """``text`` with the plane named ``floor`` drawn ``half_size`` metres to each side, its material's
    checker repeated as often per metre as before and the model's ``statistic extent`` (camera clipping
    distances, derived from the geoms' sizes) kept at the original model's."""
    root = ET.fromstring(text)
    floor = root.find("worldbody/geom[@name='floor']")
    if floor is None or floor.get("type") != "plane":
        raise ValueError("large_floor needs a plane geom named 'floor' in the worldbody")
    with _muted_mujoco_warnings():
        extent = mujoco.MjModel.from_xml_string(text).stat.extent
    old_x, old_y, *spacing = (float(v) for v in floor.get("size", "0 0 0").split())
    floor.set("size", _numbers([half_size, half_size, *spacing]))
    material = root.find(f"asset/material[@name='{floor.get('material')}']")
    if material is not None and "texrepeat" in material.attrib:
        repeat_x, repeat_y = (float(v) for v in material.get("texrepeat").split())
        material.set("texrepeat", _numbers([repeat_x * half_size / old_x, repeat_y * half_size / old_y]))
    statistic = root.find("statistic")
    if statistic is None:
        statistic = ET.SubElement(root, "statistic")
    statistic.set("extent", repr(float(extent)))
    return ET.tostring(root, encoding="unicode")


def render_ready(text: str) -> str:
    """:func:`large_floor` of :func:`explicit_inertials`: what the HalfCheetah models compile from."""
    return large_floor(explicit_inertials(text))


def half_cheetah_xml_path() -> str:
    """Path of Gymnasium's ``half_cheetah.xml`` rewritten by :func:`render_ready` (cached)."""
    with open(os.path.join(ASSETS, "half_cheetah.xml")) as handle:
        return cached_xml("half_cheetah", handle.read(), build=render_ready)


def _bodies(root: ET.Element) -> Iterator[ET.Element]:
    """The ``<body>`` elements in MuJoCo's body order (depth first, in document order)."""
    worldbody = root.find("worldbody")
    return iter(()) if worldbody is None else worldbody.iter("body")


def _numbers(values) -> str:
    return " ".join(repr(float(v)) for v in values)


@contextlib.contextmanager
def _muted_mujoco_warnings() -> Iterator[None]:
    """MuJoCo's warnings dropped while the original text is compiled for reference (the rewritten
    text's own compile, when an env is made, reports any warning it has)."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
