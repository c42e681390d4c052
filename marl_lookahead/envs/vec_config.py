"""How the copies of a vector env are run (the transport), as one value: :class:`VecConfig`.

:func:`~marl_lookahead.envs.make_vec` takes it, the :class:`~marl_lookahead.Trainer` takes it as
``vec=`` and writes it into its checkpoints, a run config holds it as ``vec: {backend: ray, ...}``
(``--set vec.backend=ray``). Every option is declared and checked here only. Options of the transport
change how the copies run, never what a step computes (``on_non_finite`` decides what a faulty copy
does); the number of copies, which sizes every batch, is not one of them.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from marl_lookahead.envs.checks import ON_NON_FINITE
from marl_lookahead.validation import check_positive

BACKENDS = ("sync", "async", "ray")  # the backends of VecParallelEnv (Python-level copies)
NATIVE_BACKEND = "native"  # an env's own vector env, registered as its spec's vector_entry_point
MAKE_VEC_BACKENDS = (*BACKENDS, NATIVE_BACKEND)
ON_WORKER_FAILURE = ("restart", "raise")
# the flat run-config / Trainer keys of older versions, by the VecConfig field each one is now
LEGACY_KEYS = {
    "vec_backend": "backend",
    "step_timeout": "step_timeout",
    "on_non_finite": "on_non_finite",
    "envs_per_actor": "envs_per_actor",
    "on_worker_failure": "on_worker_failure",
}


@dataclass(frozen=True)
class VecConfig:
    """The transport of :func:`~marl_lookahead.envs.make_vec`'s copies; checked on construction (a bad
    value or a combination the backend cannot run raises ``ValueError`` naming the field).

    :param backend: ``"sync"`` (copies stepped in this process), ``"async"`` (one worker process per
        copy), ``"ray"`` (copies in Ray actors), ``"native"`` (the env's own vector env, e.g. SMAX's one
        jitted call; envs registered with a ``vector_entry_point``) or None: ``"native"`` where the env
        has one, else ``"sync"``.
    :param step_timeout: seconds a worker (``"async"``) or an env actor (``"ray"``) may take to answer a
        reset / step / snapshot before it counts as hung (None: wait forever).
    :param on_non_finite: what a NaN/inf obs, state or reward of a copy does: ``"ignore"`` passes it on
        (flagged in ``info["non_finite"]``), ``"reset"`` resets the copy and marks the step truncated
        with reward 0, ``"raise"`` raises :class:`~marl_lookahead.envs.errors.NonFiniteEnvError`.
    :param start_method: ``"async"``: the multiprocessing start method of the workers (None: the
        platform's, ``"forkserver"`` instead of ``"fork"`` once jax is loaded); ``"ray"``: that of env
        processes inside the actors, ``"forkserver"`` or ``"spawn"`` (never ``"fork"``).
    :param envs_per_actor: ``"ray"``: copies per actor (None: 1).
    :param on_worker_failure: ``"ray"``: an actor that dies or hangs is restarted and its copies reset,
        the lost step coming back truncated (``"restart"``), or raises naming the copies (``"raise"``).
    :param max_restarts: ``"ray"``: restarts per actor (-1: unlimited).
    :param address: ``"ray"``: the cluster to join (None: the running Ray, else ``RAY_ADDRESS``, else an
        embedded one).
    """

    backend: str | None = None
    step_timeout: float | None = None
    on_non_finite: str = "ignore"
    start_method: str | None = None
    envs_per_actor: int | None = None
    on_worker_failure: str = "restart"
    max_restarts: int = 3
    address: str | None = None

    def __post_init__(self) -> None:
        backend = self.backend
        if backend is not None and backend not in MAKE_VEC_BACKENDS:
            raise ValueError(f"backend must be None or one of {MAKE_VEC_BACKENDS}, got {backend!r}")
        if self.on_non_finite not in ON_NON_FINITE:
            raise ValueError(f"on_non_finite must be one of {ON_NON_FINITE}, got {self.on_non_finite!r}")
        check_positive("step_timeout", self.step_timeout, none_ok=True)
        if self.step_timeout is not None and backend not in ("async", "ray"):
            raise ValueError(
                f"step_timeout={self.step_timeout!r} needs backend='async' or 'ray' (an env stepped in this "
                f"process cannot be interrupted), got backend={backend!r}"
            )
        check_positive("envs_per_actor", self.envs_per_actor, integer=True, none_ok=True)
        if self.on_worker_failure not in ON_WORKER_FAILURE:
            raise ValueError(f"on_worker_failure must be one of {ON_WORKER_FAILURE}, got {self.on_worker_failure!r}")
        restarts = self.max_restarts
        if isinstance(restarts, bool) or not isinstance(restarts, int) or restarts < -1:
            raise ValueError(f"max_restarts must be an integer >= -1 (-1: unlimited), got {restarts!r}")
        if self.address is not None and not isinstance(self.address, str):
            raise ValueError(f"address must be None or a string, got {self.address!r}")
        if backend != "ray":
            for field in ("envs_per_actor", "on_worker_failure", "max_restarts", "address"):
                value = getattr(self, field)
                if value != _DEFAULTS[field]:
                    raise ValueError(f"{field}={value!r} needs backend='ray', got backend={backend!r}")
        self._check_start_method()

    def _check_start_method(self) -> None:
        method, allowed = self.start_method, tuple(multiprocessing.get_all_start_methods())
        if method is None:
            return
        if self.backend == "ray":
            safe = _ray_start_methods()
            if method not in safe:
                raise ValueError(
                    f"start_method for env processes inside Ray actors must be None or one of {safe} "
                    f"(a forked child of a Ray worker can hang), got {method!r}"
                )
        elif self.backend != "async":
            raise ValueError(f"start_method={method!r} needs backend='async', got backend={self.backend!r}")
        elif method not in allowed:
            raise ValueError(f"start_method must be None or one of {allowed}, got {method!r}")

    def worker_start_method(self) -> str | None:
        """The start method the worker processes get (see ``start_method``); None for the other backends."""
        if self.backend == "ray":
            return self.start_method or _ray_start_methods()[0]
        if self.backend != "async":
            return None
        if self.start_method is not None:
            return self.start_method
        default = multiprocessing.get_context().get_start_method()
        if "jax" in sys.modules and default == "fork":  # jax is multithreaded: a forked child deadlocks
            return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
        return default

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-serializable (what ``vec_config`` reads back)."""
        return dataclasses.asdict(self)


_DEFAULTS = {field.name: field.default for field in dataclasses.fields(VecConfig)}
VEC_FIELDS = tuple(_DEFAULTS)


def _ray_start_methods() -> tuple[str, ...]:
    return tuple(m for m in ("forkserver", "spawn") if m in multiprocessing.get_all_start_methods())


def vec_config(value: VecConfig | Mapping[str, Any] | str | None, **defaults: Any) -> VecConfig:
    """``value`` as a :class:`VecConfig`: one is taken as it is; a backend name, a mapping of fields or
    None (all defaults) get ``defaults`` for the fields they leave out (an unknown field raises
    ``TypeError`` naming the fields)."""
    if isinstance(value, VecConfig):
        return value
    if value is None or isinstance(value, str):
        fields = {} if value is None else {"backend": value}
    elif isinstance(value, Mapping):
        fields = dict(value)
    else:
        raise TypeError(
            f"vec={value!r} is not allowed; use a VecConfig, a mapping of its fields, a backend name or None"
        )
    unknown = sorted(str(key) for key in fields if key not in _DEFAULTS)
    if unknown:
        raise TypeError(f"unknown vec field(s) {unknown}; VecConfig fields: {', '.join(_DEFAULTS)}")
    return VecConfig(**{**defaults, **fields})


def nest_legacy_keys(config: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of the flat config ``config`` (a run config, a ``trainer.json`` config, ``Trainer.load``
    overrides) with the transport keys of older versions (:data:`LEGACY_KEYS`: ``vec_backend``,
    ``step_timeout``, ...) moved under ``vec`` as :class:`VecConfig` fields; ``ValueError`` when a field
    is given both ways."""
    out = dict(config)
    legacy = {LEGACY_KEYS[key]: out.pop(key) for key in LEGACY_KEYS if key in config}
    if not legacy:
        return out
    vec = out.get("vec")
    given = vec.to_dict() if isinstance(vec, VecConfig) else dict(vec or {})
    twice = sorted(field for field in legacy if field in given)
    if twice:
        old = [key for key, field in LEGACY_KEYS.items() if field in twice]
        raise ValueError(f"{old} and vec's {twice} set the same transport option; keep only vec")
    out["vec"] = {**given, **legacy}
    return out
