"""Small helpers shared by the algos modules: argument checks and minibatching."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np


def check_positive(name: str, value: float, integer: bool = False) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is a positive number (an int if asked)."""
    kind = "int" if integer else "number"
    ok = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
    if isinstance(value, bool) or not ok or not value > 0 or not np.isfinite(value):
        raise ValueError(f"{name}={value!r} is not allowed; it must be a positive finite {kind}")


def check_fraction(name: str, value: float) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``0 <= value <= 1``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not 0 <= value <= 1:
        raise ValueError(f"{name}={value!r} is not allowed; it must be a number in [0, 1]")


def minibatches(n: int, batch_size: int, rng: np.random.Generator) -> Iterator[np.ndarray]:
    """Shuffled index chunks of ``batch_size`` covering ``range(n)`` once (the last may be smaller)."""
    order = rng.permutation(n)
    for start in range(0, n, batch_size):
        yield order[start : start + batch_size]
