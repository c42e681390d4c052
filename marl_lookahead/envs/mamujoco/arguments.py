"""Validation of the constructor arguments that pick categories and custom factorizations."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from marl_lookahead.envs.mamujoco.scenarios import Scenario

FACTORIZATION_KEYS = ("partition", "edges", "globals")


def category_list(value: Any, allowed: Sequence[str], name: str) -> tuple[str, ...]:
    """``value`` as a tuple of category names; ValueError for a bare string or an unknown name."""
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ValueError(
            f"{name} must be a list of category names such as ['qpos', 'qvel'], got {value!r}; "
            f"allowed categories: {', '.join(allowed)}"
        )
    unknown = [c for c in value if not isinstance(c, str) or c not in allowed]
    if unknown:
        raise ValueError(f"unknown categories {unknown} in {name}; allowed categories: {', '.join(allowed)}")
    return tuple(value)


def categories_by_depth(value: Any, allowed: Sequence[str], depth: int) -> list[tuple[str, ...]]:
    """One category tuple per depth ``0..depth`` (the last given entry repeats)."""
    if isinstance(value, str) or not isinstance(value, Sequence) or not value:
        raise ValueError(
            "local_categories must be a non-empty list holding one list of category names per depth, "
            f"e.g. [['qpos', 'qvel'], ['qpos']], got {value!r}"
        )
    table = [category_list(entry, allowed, f"local_categories[{d}]") for d, entry in enumerate(value)]
    return [table[min(d, len(table) - 1)] for d in range(depth + 1)]


def custom_factorization(
    value: Any, scenario: Scenario, actuated: Mapping[str, int]
) -> tuple[tuple[tuple[str, ...], ...], tuple[tuple[str, ...], ...], tuple[str, ...]]:
    """``(partition, edges, global labels)`` of an ``agent_factorization`` dict.

    ``{"partition": [[label, ...] per agent], "edges": [[label, ...], ...], "globals": [label, ...]}``;
    edges and globals default to the scenario's. The partition must give every actuated joint
    (``actuated``: label -> actuator) to exactly one agent.
    """
    if not isinstance(value, Mapping) or "partition" not in value or set(value) - set(FACTORIZATION_KEYS):
        raise ValueError(
            f"agent_factorization must be a dict with key 'partition' and optional keys 'edges', 'globals' "
            f"(lists of node labels), got {value!r}"
        )
    labels = [node.label for node in scenario.nodes]
    partition = _label_lists(value["partition"], labels, "agent_factorization['partition']")
    given = [label for agent in partition for label in agent]
    missing = [label for label in actuated if label not in given]
    repeated = sorted({label for label in given if given.count(label) > 1})
    if missing or repeated or not all(partition):
        raise ValueError(
            f"agent_factorization['partition'] must give each actuated joint to exactly one agent and "
            f"every agent at least one joint; missing: {missing}, repeated: {repeated}; joints: {list(actuated)}"
        )
    edges = _label_lists(value["edges"], labels, "agent_factorization['edges']") if "edges" in value else scenario.edges
    global_labels = [node.label for node in scenario.globals]
    if "globals" in value:
        globals_ = _label_lists([value["globals"]], global_labels, "agent_factorization['globals']")[0]
    else:
        globals_ = tuple(global_labels)
    return partition, edges, globals_


def _label_lists(value: Any, allowed: Sequence[str], name: str) -> tuple[tuple[str, ...], ...]:
    """A list of lists of labels, each label one of ``allowed``."""
    if (
        isinstance(value, str)
        or not isinstance(value, Sequence)
        or any(isinstance(entry, str) or not isinstance(entry, Sequence) for entry in value)
    ):
        raise ValueError(f"{name} must be a list of lists of node labels, got {value!r}; labels: {list(allowed)}")
    unknown = [label for entry in value for label in entry if label not in allowed]
    if unknown:
        raise ValueError(f"unknown node labels {unknown} in {name}; valid labels: {list(allowed)}")
    return tuple(tuple(entry) for entry in value)
