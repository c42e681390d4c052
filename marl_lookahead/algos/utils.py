"""Small helpers shared by the algos modules: argument checks, minibatching, phase timers and a JSON
encoding of nested env snapshots."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from marl_lookahead.validation import check_positive

__all__ = ["check_positive", "check_fraction", "minibatches", "timed", "to_json", "from_json"]


def check_fraction(name: str, value: float) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``0 <= value <= 1``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not 0 <= value <= 1:
        raise ValueError(f"{name}={value!r} is not allowed; it must be a number in [0, 1]")


def minibatches(n: int, batch_size: int, rng: np.random.Generator) -> Iterator[np.ndarray]:
    """Shuffled index chunks of ``batch_size`` covering ``range(n)`` once (the last may be smaller)."""
    order = rng.permutation(n)
    for start in range(0, n, batch_size):
        yield order[start : start + batch_size]


@contextmanager
def timed(times: dict[str, float], key: str) -> Iterator[None]:
    """Add the wall time of the ``with`` block to ``times[key]`` (seconds)."""
    start = time.perf_counter()
    try:
        yield
    finally:
        times[key] = times.get(key, 0.0) + time.perf_counter() - start


def to_json(value: Any) -> Any:
    """Nested dicts (str keys), lists, tuples, numpy arrays/scalars and plain scalars as JSON values.

    Arrays keep dtype and shape (floats round-trip exactly through JSON's shortest repr).
    """
    if isinstance(value, (np.ndarray, np.generic)):
        array = np.asarray(value)
        return {
            "__array__": array.tolist(),
            "dtype": array.dtype.str,
            "shape": list(array.shape),
            "scalar": isinstance(value, np.generic),
        }
    if isinstance(value, dict):
        bad = [key for key in value if not isinstance(key, str)]
        if bad:
            raise TypeError(f"snapshot dict keys must be str to save them as JSON, got {bad[:3]}")
        return {key: to_json(item) for key, item in value.items()}
    if isinstance(value, tuple):
        return {"__tuple__": [to_json(item) for item in value]}
    if isinstance(value, list):
        return [to_json(item) for item in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"cannot save a {type(value).__name__} in a JSON snapshot: {value!r:.80}")


def from_json(value: Any) -> Any:
    """Invert :func:`to_json`."""
    if isinstance(value, list):
        return [from_json(item) for item in value]
    if not isinstance(value, dict):
        return value
    if "__array__" in value:
        array = np.array(value["__array__"], dtype=np.dtype(value["dtype"])).reshape(value["shape"])
        return array[()] if value["scalar"] else array
    if "__tuple__" in value:
        return tuple(from_json(item) for item in value["__tuple__"])
    return {key: from_json(item) for key, item in value.items()}
