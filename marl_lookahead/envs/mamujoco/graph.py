"""The joint graph of a robot and the "obsk" observation built on it.

Nodes are joints (one actuator each, or none for global nodes); hyperedges connect joints that touch.
An agent observing at depth ``k`` sees its own joints (depth 0), then the joints first reached after
1, ..., k hyperedge hops, with per-depth categories, then the global nodes with the global
categories. Per-body categories (``cinert``, ``cvel``, ``cfrc_ext``) list each body once per section.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from marl_lookahead.envs.mamujoco.quantities import BODY_FIELD_WIDTH, ModelIndex, Quantity

JOINT_CATEGORIES = ("qpos", "qvel", "qfrc_actuator")
BODY_CATEGORIES = ("cinert", "cvel", "cfrc_ext")
STANDARD_CATEGORIES = JOINT_CATEGORIES + BODY_CATEGORIES

Custom = Callable[[ModelIndex], Sequence[Quantity]]


@dataclass(frozen=True, eq=False)
class Node:
    """A graph node: ``label`` (unique in its scenario), the MuJoCo ``joint`` it reads (None for
    body-only nodes), the ``bodies`` its per-body categories read, and ``custom`` categories whose
    quantities replace the standard ones (an empty result hides a category)."""

    label: str
    joint: str | None = None
    bodies: tuple[str | int, ...] = ()
    custom: Mapping[str, Custom] = field(default_factory=dict)


def nodes_by_depth(
    own: Sequence[str], edges: Sequence[Sequence[str]], k: int, order: Mapping[str, int]
) -> list[list[str]]:
    """Labels at hop distance 0..k from ``own`` (breadth-first), each depth sorted by ``order``."""
    seen, frontier = set(own), set(own)
    depths = [sorted(frontier, key=order.__getitem__)]
    for _ in range(k):
        reached = {other for edge in edges if frontier.intersection(edge) for other in edge}
        frontier = reached - seen
        seen |= frontier
        depths.append(sorted(frontier, key=order.__getitem__))
    return depths


def observation_quantities(
    depths: Sequence[Sequence[Node]],
    local_categories: Sequence[Sequence[str]],
    global_nodes: Sequence[Node],
    global_categories: Sequence[str],
    index: ModelIndex,
    clips: Mapping[str, tuple[float, float]],
) -> list[Quantity]:
    """An agent's observation as quantities: local part (depth by depth, node by node, category by
    category), then the global part (category by category, node by node)."""
    local = [
        (node, category) for depth, nodes in enumerate(depths) for node in nodes for category in local_categories[depth]
    ]
    global_ = [(node, category) for category in global_categories for node in global_nodes]
    return _section(local, index, clips) + _section(global_, index, clips)


def _section(
    items: Sequence[tuple[Node, str]], index: ModelIndex, clips: Mapping[str, tuple[float, float]]
) -> list[Quantity]:
    """Quantities of ``(node, category)`` items, listing each (category, body) pair only once."""
    seen_bodies: set[tuple[str, int]] = set()
    out: list[Quantity] = []
    for node, category in items:
        if category in node.custom:
            quantities = list(node.custom[category](index))
        elif category in BODY_CATEGORIES:
            quantities = []
            for body in map(index.body_id, node.bodies):
                if (category, body) not in seen_bodies:
                    seen_bodies.add((category, body))
                    width = BODY_FIELD_WIDTH[category]
                    quantities += [Quantity(category, body * width + j) for j in range(width)]
        elif category in JOINT_CATEGORIES and node.joint is not None:
            addresses = index.qpos(node.joint) if category == "qpos" else index.dofs(node.joint)
            quantities = [Quantity(category, a) for a in addresses]
        else:
            quantities = []
        out += [q.clipped(clips.get(category)) for q in quantities]
    return out
