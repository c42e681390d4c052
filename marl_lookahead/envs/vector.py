"""Vectorized multi-agent envs on gymnasium's ``SyncVectorEnv`` / ``AsyncVectorEnv``.

A :class:`~marl_lookahead.envs.joint.JointEnv` adapter turns one PettingZoo ``ParallelEnv`` into a
single-agent ``gym.Env`` whose observation is ``{"obs": {agent: obs}, "state": state}`` and whose action
is ``{agent: action}``; gymnasium then batches, auto-resets (in the same step) and, for the async
backend, runs the copies in worker processes. :class:`VecParallelEnv` hands the batch back in the
multi-agent layout a trainer wants, checks the actions before any copy sees them, and turns faults of
the copies (an exception, a hung or dead worker, NaN/inf numbers) into clear errors or per-copy resets.
It implements the vector-env contract of :mod:`~marl_lookahead.envs.contract`; the checks it shares with
the native vector envs are in :mod:`~marl_lookahead.envs.checks`.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
from pettingzoo import ParallelEnv

from marl_lookahead.envs.checks import NonFiniteChecks, batch_actions, cut_episodes, infos_have_action_masks
from marl_lookahead.envs.contract import ResetInfo, StepInfo, VectorEnv
from marl_lookahead.envs.errors import EnvTimeoutError, EnvWorkerError
from marl_lookahead.envs.joint import JointEnv, no_snapshots
from marl_lookahead.envs.vec_config import (
    BACKENDS,
    MAKE_VEC_BACKENDS,
    NATIVE_BACKEND,
    VEC_FIELDS,
    VecConfig,
    vec_config,
)
from marl_lookahead.validation import check_positive


class VecParallelEnv(NonFiniteChecks):
    """``n`` copies of a cooperative ``ParallelEnv`` stepped together.

    Shapes: observations ``{agent: (n, *obs_shape)}``, actions ``{agent: (n, *act_shape)}`` (Discrete:
    ``(n,)`` ints), rewards/terminated/truncated ``(n,)``, states ``(n, S)``. Episodes auto-reset in the
    step that ends them: the returned obs/state are the new episode's, and ``info["final_obs"]`` /
    ``info["final_state"]`` hold the last obs/state of the episode that just ended (equal to the
    returned ones where nothing ended). ``info["done"]`` is ``terminated | truncated``. The envs' own
    infos arrive batched by gymnasium under ``info["team"]`` (one info dict shared by all agents) or
    ``info["agents"][agent]`` (see :class:`JointEnv`).

    Action masks: when the env's reset infos carry ``infos[agent]["action_mask"]`` (decided once, on a
    probe copy at construction: :attr:`has_action_masks`), reset and step add
    ``info["action_masks"] = {agent: (n, A) bool}``, the masks for the returned obs (a new episode's
    after an auto-reset). Every copy must give every agent a mask that allows some action, else
    ``ValueError``. Success: step adds ``info["episode_success"]``, float ``(n,)``: the ``success`` flag
    of the step that ended a copy's episode (gymnasium keeps that step's infos under
    ``info["final_info"]``), NaN where no episode ended or the env reports no success.

    Faults: bad actions raise ``ValueError`` before any copy sees them. An exception in a copy raises
    :class:`EnvWorkerError` (env index, original exception); on the async backend a dead worker does
    too, and a worker that does not answer a reset/step/snapshot within ``step_timeout`` seconds raises
    :class:`EnvTimeoutError`. Either closes the vector env, worker processes included.

    Transport (``vec``, a :class:`~marl_lookahead.envs.vec_config.VecConfig` or a backend name):
    ``"sync"`` steps the copies in this process, ``"async"`` in worker processes started with
    ``vec.worker_start_method()`` (:attr:`start_method`; None for sync), ``"ray"`` in Ray actors of
    ``vec.envs_per_actor`` copies (:mod:`marl_lookahead.envs.ray_vector`). A Ray actor that dies or hangs
    past ``step_timeout`` is restarted up to ``max_restarts`` times; with ``on_worker_failure="restart"``
    its copies are re-created and reset, and the lost step comes back truncated with reward 0 and
    ``info["worker_restarted"]`` (bool ``(n,)``) True for them (:attr:`worker_restarts` counts the
    restarts); ``"raise"`` raises :class:`EnvWorkerError` / :class:`EnvTimeoutError` naming the copies.

    Non-finite numbers: ``info["non_finite"]`` (bool ``(n,)``) marks the copies whose obs, state or
    reward (or final obs/state) held NaN/inf in this step, and :attr:`non_finite_count` counts them.
    ``on_non_finite="ignore"`` (default) passes the numbers on; ``"reset"`` resets those copies, so
    obs/state are a new episode's, sets their reward and the NaN/inf entries of final obs/state to 0,
    and marks the step truncated: a trainer should drop these transitions; ``"raise"`` raises
    :class:`NonFiniteEnvError` naming the copy and what was not finite. A reset that returns NaN/inf
    raises with ``"reset"`` and ``"raise"``.
    """

    def __init__(
        self, env_fns: list[Callable[[], ParallelEnv]], vec: VecConfig | str = "sync", seed: int | None = None
    ):
        vec = vec_config(vec)
        if vec.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {vec.backend!r}")
        self.vec, backend = vec, vec.backend
        self.start_method = vec.worker_start_method()
        probe = env_fns[0]()
        self.possible_agents = list(probe.possible_agents)
        self._observation_spaces = {a: probe.observation_space(a) for a in self.possible_agents}
        self._action_spaces = {a: probe.action_space(a) for a in self.possible_agents}
        self.state_space = probe.state_space
        self._env_name = type(probe).__name__
        self._snapshots = callable(getattr(probe, "get_env_state", None))
        try:
            self.has_action_masks = infos_have_action_masks(probe.reset(seed=seed)[1], self.possible_agents)
        finally:
            probe.close()
        self.backend, self.step_timeout, self.on_non_finite = backend, vec.step_timeout, vec.on_non_finite
        joint_fns = [_JointFactory(fn, i, in_worker=backend != "sync") for i, fn in enumerate(env_fns)]
        if backend == "sync":
            self._vec = SyncVectorEnv(joint_fns, autoreset_mode=AutoresetMode.SAME_STEP)
        elif backend == "ray":
            from marl_lookahead.envs.ray_vector import RayVectorEnv

            self._vec = RayVectorEnv(joint_fns, vec, seed=seed)
        else:
            self._vec = AsyncVectorEnv(joint_fns, autoreset_mode=AutoresetMode.SAME_STEP, context=self.start_method)
        self.num_envs = len(env_fns)
        self._seed = seed
        self.non_finite_count = 0

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    @property
    def worker_restarts(self) -> int:
        """Env actors restarted so far (``backend="ray"``; 0 on the other backends)."""
        return self._vec.worker_restarts if self.backend == "ray" else 0

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], ResetInfo]:
        """Reset every copy; copy ``i`` is seeded with ``seed + i`` (default: the constructor's seed)."""
        seed = self._seed if seed is None else seed
        observation, info = self._call("reset", seed=seed)
        obs, state = observation["obs"], observation["state"]
        bad = self._non_finite(obs, state)
        mask = self._count(bad)
        if bad and self.on_non_finite != "ignore":
            self._raise_non_finite(bad, "reset")
        info.update(state=state, non_finite=mask)
        if self.has_action_masks:
            info["action_masks"] = self._action_masks(info)
        return obs, info

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, StepInfo]:
        observation, rewards, terminated, truncated, info = self._call("step", self._check_actions(actions))
        obs, state = observation["obs"], observation["state"]
        done = terminated | truncated
        final_obs = {agent: value.copy() for agent, value in obs.items()}
        final_state = state.copy()
        for i in np.flatnonzero(done):
            last = info["final_obs"][i]
            final_state[i] = last["state"]
            for agent in self.possible_agents:
                final_obs[agent][i] = last["obs"][agent]
        bad = self._non_finite(obs, state, (rewards, final_obs, final_state, done))
        mask = self._count(bad)
        if bad and self.on_non_finite == "raise":
            self._raise_non_finite(bad, "step")
        success = self._episode_success(info, done)
        masks = self._action_masks(info) if self.has_action_masks else None
        if bad and self.on_non_finite == "reset":
            reset_info = self._reset_copies(mask, obs, state)
            done = cut_episodes(mask, rewards, final_obs, final_state, terminated, truncated)
            success[mask] = np.nan  # the episode was cut, not played to its end
            if masks is not None:
                for agent, fresh in self._action_masks(reset_info, mask).items():
                    masks[agent][mask] = fresh[mask]
        info.update(
            state=state,
            final_obs=final_obs,
            final_state=final_state,
            done=done,
            non_finite=mask,
            episode_success=success,
        )
        if masks is not None:
            info["action_masks"] = masks
        return obs, rewards, terminated, truncated, info

    def get_env_states(self) -> list[dict[str, Any]]:
        """One snapshot per copy (physics, RNG and step counter), from which
        :meth:`set_env_states` continues every episode exactly where it was."""
        if not self._snapshots:
            raise no_snapshots(self._env_name, "get_env_state")
        return list(self._call("call", "env_state"))

    def set_env_states(self, snapshots: list[dict[str, Any]]) -> None:
        """Restore the copies from :meth:`get_env_states` (call after :meth:`reset`)."""
        if len(snapshots) != self.num_envs:
            raise ValueError(f"snapshots must hold one entry per env ({self.num_envs}), got {len(snapshots)}")
        if not self._snapshots:
            raise no_snapshots(self._env_name, "set_env_state")
        self._call("set_attr", "env_state", list(snapshots))

    def render(self):
        return self._vec.render()

    def close(self) -> None:
        self._vec.close()

    def __enter__(self) -> VecParallelEnv:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ faults
    def _call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        """``self._vec.<method>(...)``; on the async backend with the step timeout, and worker faults
        turned into :class:`EnvWorkerError` / :class:`EnvTimeoutError` after closing everything."""
        try:
            if self.backend != "async":
                return getattr(self._vec, method)(*args, **kwargs)
            with _without_worker_error_logs():
                if method in ("reset", "step", "call"):
                    getattr(self._vec, f"{method}_async")(*args, **kwargs)
                    return getattr(self._vec, f"{method}_wait")(timeout=self.step_timeout)
                return getattr(self._vec, method)(*args, **kwargs)
        except multiprocessing.TimeoutError:
            pipes = self._vec.parent_pipes
            silent = [i for i, pipe in enumerate(pipes) if pipe is not None and not pipe.poll()]
            self._shut_down()
            raise EnvTimeoutError(
                f"env worker(s) {silent} did not answer {method} within step_timeout={self.step_timeout} s; "
                "all workers were killed",
                silent,
            ) from None
        except EnvWorkerError as error:
            self._shut_down()
            # gymnasium re-raises a worker's exception as ``type(e)(e)``: hand back the worker's own
            original = error.args[0] if error.args and isinstance(error.args[0], EnvWorkerError) else error
            raise original from None
        except (EOFError, OSError) as error:  # a worker's pipe broke: the process died
            if self.backend != "async":
                raise
            dead = self._dead_workers()
            self._shut_down()
            reasons = ", ".join(f"env {i} ({_exit_reason(code)})" for i, code in dead) or "unknown workers"
            raise EnvWorkerError(
                f"env worker(s) died during {method}: {reasons}", dead[0][0] if dead else None
            ) from error

    def _dead_workers(self, wait: float = 1.0) -> list[tuple[int, int | None]]:
        """``(index, exit code)`` of the finished worker processes, waiting up to ``wait`` s for one."""
        deadline = time.monotonic() + wait
        while True:
            dead = [(i, p.exitcode) for i, p in enumerate(self._vec.processes) if not p.is_alive()]
            if dead or time.monotonic() > deadline:
                return dead
            time.sleep(0.01)

    def _shut_down(self) -> None:
        """Close after a fault; on the async backend kill the workers instead of asking them to stop."""
        if self.backend == "async":
            _kill_workers(self._vec)
        else:
            self._vec.close()

    # ------------------------------------------------------------------ inputs and numbers
    def _check_actions(self, actions: Any) -> dict[str, np.ndarray]:
        return batch_actions(actions, self.possible_agents, self._action_spaces, self.num_envs)

    def _reset_copies(self, mask: np.ndarray, obs: dict[str, np.ndarray], state: np.ndarray) -> dict[str, Any]:
        """Reset the copies in ``mask``, write their new first obs/state into ``obs``/``state`` and
        return the reset's batched info (valid in the ``mask`` rows)."""
        observation, info = self._call("reset", options={"reset_mask": mask})
        for agent in self.possible_agents:
            obs[agent][mask] = observation["obs"][agent][mask]
        state[mask] = observation["state"][mask]
        still = {i: w for i, w in self._non_finite(obs, state).items() if mask[i]}
        if still:
            self._raise_non_finite(still, "reset")
        return info

    # ------------------------------------------------------------------ masks and success
    def _action_masks(self, info: dict[str, Any], rows: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """``{agent: (n, A) bool}`` from the batched env infos; ``ValueError`` naming the copy and agent
        when a copy in ``rows`` (bool ``(n,)``, default all) gives no mask or one that allows nothing."""
        wanted = np.ones(self.num_envs, dtype=bool) if rows is None else rows
        per_agent = info.get("agents")
        masks = {}
        for agent in self.possible_agents:
            part = info.get("team", {}) if per_agent is None else per_agent.get(agent, {})
            present = part.get("_action_mask", np.zeros(self.num_envs, dtype=bool))
            missing = np.flatnonzero(wanted & ~present)
            if missing.size:
                raise ValueError(
                    f"env {missing[0]} gave no infos[{agent!r}]['action_mask'] although the env provides "
                    "action masks; every reset and step must give one per agent"
                )
            mask = part["action_mask"].astype(bool)
            empty = np.flatnonzero(wanted & ~mask.any(axis=1))
            if empty.size:
                raise ValueError(
                    f"env {empty[0]} gave {agent!r} an action mask that allows no action: "
                    f"{mask[empty[0]].astype(int).tolist()}"
                )
            masks[agent] = mask
        return masks

    def _episode_success(self, info: dict[str, Any], done: np.ndarray) -> np.ndarray:
        """``(n,)`` float: the ``success`` flag in the ending step's infos where ``done``, else NaN."""
        success = np.full(self.num_envs, np.nan)
        final = info.get("final_info")
        if final is None:
            return success
        parts = [final.get("team", {})] + [final.get("agents", {}).get(a, {}) for a in self.possible_agents]
        for part in parts:  # the shared info, else the first agent that reports one
            if "success" in part:
                rows = done & part["_success"] & np.isnan(success)
                success[rows] = part["success"][rows]
        return success


def _exit_reason(code: int | None) -> str:
    if code is not None and code < 0:
        return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


@contextlib.contextmanager
def _without_worker_error_logs() -> Iterator[None]:
    """Drop the warnings by which gymnasium logs a worker's exception: the :class:`EnvWorkerError` raised
    instead carries its message, copy and traceback."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"(\x1b\[\d+m)?ERROR: ", category=UserWarning)
        yield


def _kill_workers(vec: AsyncVectorEnv) -> None:
    """Kill and reap every worker of ``vec``, drop any pending call, and close ``vec``. The pipes are closed
    first, so that ``close`` finds nothing left to wait for (a closed pipe never answers)."""
    for process in vec.processes:
        if process.is_alive():
            process.kill()
        process.join()
    for pipe in vec.parent_pipes:
        if pipe is not None:
            pipe.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's "close while waiting for a pending call": dropped on purpose
        vec.close(terminate=True)


class _WorkerJointEnv(JointEnv):
    """The :class:`JointEnv` of a worker process. gymnasium sends only a worker's exception back (and
    re-raises it as ``type(e)(e)``), so every fault here is an :class:`EnvWorkerError` naming the copy
    and carrying the worker's traceback text (``worker_traceback``); snapshot faults included."""

    def _fault(self, what: str, error: Exception) -> EnvWorkerError:
        fault = super()._fault(what, error)
        fault.worker_traceback = traceback.format_exc()
        return fault

    @property
    def env_state(self) -> dict[str, Any]:
        try:
            return JointEnv.env_state.fget(self)
        except Exception as error:
            raise self._snapshot_fault(error) from error

    @env_state.setter
    def env_state(self, snapshot: dict[str, Any]) -> None:
        try:
            JointEnv.env_state.fset(self, snapshot)
        except Exception as error:
            raise self._snapshot_fault(error) from error

    def _snapshot_fault(self, error: Exception) -> EnvWorkerError:
        fault = EnvWorkerError(f"env {self.index} raised {type(error).__name__}: {error}", self.index)
        fault.worker_traceback = traceback.format_exc()
        return fault


class _JointFactory:
    """Picklable ``() -> JointEnv`` (the async backend sends factories to worker processes). In a worker,
    Ctrl-C is ignored (the main process decides when to stop) and SIGTERM keeps its default action."""

    def __init__(self, env_fn: Callable[[], ParallelEnv], index: int = 0, in_worker: bool = False) -> None:
        self.env_fn, self.index, self.in_worker = env_fn, index, in_worker

    def __call__(self) -> JointEnv:
        if not self.in_worker:
            return JointEnv(self.env_fn(), self.index)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        return _WorkerJointEnv(self.env_fn(), self.index)


class _RegisteredEnvFactory:
    """Picklable ``() -> make(env_id, **kwargs)``; carries the env's spec, so that an id registered only
    in this process also builds in worker processes and Ray actors."""

    def __init__(self, env_id: str, kwargs: dict[str, Any]) -> None:
        from marl_lookahead.envs.registry import spec

        self.env_id, self.kwargs, self.spec = env_id, kwargs, spec(env_id)

    def __call__(self) -> ParallelEnv:
        return self.spec.make(**self.kwargs)


def make_vec(
    env_id: str, n_envs: int, vec: VecConfig | str | None = None, seed: int | None = None, **kwargs: Any
) -> VectorEnv:
    """``n_envs`` copies of the registered env ``env_id``, stepped together as ``vec`` says.

    ``vec``: a :class:`~marl_lookahead.envs.vec_config.VecConfig` (the backend, ``step_timeout``,
    ``on_non_finite``, the Ray actor options, ...), a backend name or None (the defaults: the env's native
    vector env where it registers one, such as SMAX's jitted one, else ``"sync"``). Keyword arguments
    named like a ``VecConfig`` field build it instead (``make_vec(env_id, 4, backend="ray",
    envs_per_actor=2)``); the others go to :func:`marl_lookahead.make` for every copy (or to the native
    vector env). Every backend implements :class:`~marl_lookahead.envs.contract.VectorEnv`.

    ``seed`` seeds copy ``i`` with ``seed + i`` at the first reset.
    """
    check_positive("n_envs", n_envs, integer=True)
    from marl_lookahead.envs.registry import spec

    options = {key: kwargs.pop(key) for key in VEC_FIELDS if key in kwargs}
    if options and vec is not None:
        raise TypeError(f"make_vec got vec={vec!r} and {sorted(options)}: put every transport option in vec")
    fields = options if vec is None else vec_config(vec).to_dict()
    env_spec = spec(env_id)  # unknown ids fail here, in the caller's process, with the close matches
    allowed = MAKE_VEC_BACKENDS if env_spec.vector_entry_point is not None else BACKENDS
    backend = fields.get("backend")
    if backend is None:
        backend = NATIVE_BACKEND if env_spec.vector_entry_point is not None else "sync"
    if backend not in allowed:
        raise ValueError(
            f"backend must be None or one of {allowed} for {env_id!r}, got {backend!r}"
            + ("" if backend != NATIVE_BACKEND else " (this env has no native vector env)")
        )
    vec = VecConfig(**{**fields, "backend": backend})
    if backend == NATIVE_BACKEND:
        return env_spec.make_vec(int(n_envs), seed=seed, on_non_finite=vec.on_non_finite, **kwargs)
    return VecParallelEnv([_RegisteredEnvFactory(env_id, kwargs)] * int(n_envs), vec, seed=seed)
