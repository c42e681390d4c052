"""Small helpers shared by the algos modules: argument checks, the non-finite error, minibatching, phase
timers, torch's thread count and a JSON encoding of nested env snapshots."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch as th

from marl_lookahead.validation import check_positive

__all__ = [
    "check_positive", "check_fraction", "NonFiniteError", "check_finite", "EpochShuffles", "timed", "torch_threads",
    "to_json", "from_json",
]  # fmt: skip


def check_fraction(name: str, value: float) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``0 <= value <= 1``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not 0 <= value <= 1:
        raise ValueError(f"{name}={value!r} is not allowed; it must be a number in [0, 1]")


class NonFiniteError(FloatingPointError):
    """A loss or parameter became NaN/inf.

    :param agent: where (``"critic"`` for the centralized critic, ``"env <index>"`` for an env copy);
        defaults to "" so that the error pickles (process pools).
    :param iteration: the trainer iteration, when raised by the trainer.
    :param checkpoint: the directory holding the last good state, when the trainer saved one.
    """

    def __init__(
        self, message: str, agent: str = "", iteration: int | None = None, checkpoint: str | None = None
    ) -> None:
        super().__init__(message)
        self.agent, self.iteration, self.checkpoint = agent, iteration, checkpoint


def check_finite(agent: str, parameters: Any, what: str) -> None:
    """Raise :class:`NonFiniteError` naming ``agent`` and ``what`` if a tensor of ``parameters`` holds NaN/inf."""
    if not all(th.isfinite(p).all() for p in parameters):
        raise NonFiniteError(f"{agent}: non-finite {what} after the update", agent)


class EpochShuffles:
    """The row order of each minibatch epoch, drawn from ``rng`` on first use and then shared: every
    network trained on the same ``n`` rows in one update (each agent's actor, the critic) visits them
    in the same order in its epoch ``e``, whatever its batch size; one draw of ``rng.permutation(n)``
    per epoch instead of one per network."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._orders: dict[int, list[th.Tensor]] = {}

    def order(self, n: int, epoch: int, device: th.device | str = "cpu") -> th.Tensor:
        """A permutation of ``range(n)`` (int64 on ``device``) for epoch ``epoch`` (0, 1, ...)."""
        orders = self._orders.setdefault(n, [])
        while len(orders) <= epoch:
            orders.append(th.as_tensor(self.rng.permutation(n)))
        return orders[epoch].to(device)


@contextmanager
def timed(times: dict[str, float], key: str) -> Iterator[None]:
    """Add the wall time of the ``with`` block to ``times[key]`` (seconds)."""
    start = time.perf_counter()
    try:
        yield
    finally:
        times[key] = times.get(key, 0.0) + time.perf_counter() - start


@contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the ``with`` block with ``threads`` torch intra-op threads and restore the previous count
    afterwards (None: leave the process's setting alone)."""
    before = th.get_num_threads()
    if threads is not None and threads != before:
        th.set_num_threads(threads)
    try:
        yield
    finally:
        if th.get_num_threads() != before:
            th.set_num_threads(before)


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


class CheckpointedPart(Protocol):
    """A part of the trainer that goes into its checkpoints and owns resources (a twin, a forecast)."""

    def state_dict(self) -> dict[str, Any]:
        """In-memory copy of what an iteration changes before its real update."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`."""

    def write(self, folder: Path) -> None:
        """Write its files into a checkpoint folder."""

    def read(self, folder: Path) -> None:
        """Restore :meth:`write`'s files into this freshly built object."""

    def close(self) -> None:
        """Release its envs."""


class NothingToSave:
    """The checkpoint hooks of a :class:`CheckpointedPart` that keeps no state: nothing to copy or write."""

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass

    def write(self, folder: Path) -> None:
        pass

    def read(self, folder: Path) -> None:
        pass
