"""Env copies in Ray actors: the ``"ray"`` backend of :class:`~marl_lookahead.envs.vector.VecParallelEnv`.

:class:`RayVectorEnv` is a gymnasium ``VectorEnv`` of ``n`` :class:`~marl_lookahead.envs.joint.JointEnv`
copies held by ``ceil(n / envs_per_actor)`` Ray actors; actor ``a`` holds copies ``a*k .. a*k+k-1`` and
steps them (with gymnasium's same-step auto-reset) in one remote call, all actors at once. Each copy's
result comes back unbatched and is batched here exactly as ``SyncVectorEnv`` batches it, so results
equal the sync backend's.

Faults: an env that raises stops everything with :class:`EnvWorkerError` (as on the other backends).
An actor that dies, or does not answer a reset/step within ``step_timeout`` seconds (it is then
killed), is restarted by Ray (``max_restarts``); with ``on_worker_failure="restart"`` its copies are
re-created and reset, the lost step comes back as a truncated step with reward 0 and
``info["worker_restarted"]`` True for those copies (a trainer leaves it out of training), and
:attr:`RayVectorEnv.worker_restarts` counts the restarts. ``"raise"`` (or restarts used up) closes the
vector env and raises :class:`EnvWorkerError` (died) or :class:`EnvTimeoutError` (hung) naming the
copies.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array, iterate

from marl_lookahead.envs.errors import EnvTimeoutError, EnvWorkerError
from marl_lookahead.envs.vec_config import VecConfig

START_TIMEOUT = 300.0  # seconds an actor may take to start or restart (a process, imports, env builds)


class EnvActor:
    """``k`` env copies in one Ray actor process (the remote class is made in :class:`RayVectorEnv`).

    Env worker processes started in here use ``start_method`` (never fork: a forked child of a
    multithreaded Ray worker can hang).
    """

    def __init__(self, factories: Sequence[Callable[[], Any]], start_method: str) -> None:
        multiprocessing.set_start_method(start_method, force=True)
        self.envs = [factory() for factory in factories]

    def spaces(self) -> tuple[Any, Any, dict[str, Any]]:
        env = self.envs[0]
        return env.observation_space, env.action_space, dict(getattr(env, "metadata", {}))

    def start_method(self) -> str:
        return multiprocessing.get_start_method()

    def reset(self, seeds: Sequence[int | None], mask: Sequence[bool], options: dict | None) -> list:
        """``(obs, info)`` of each copy in ``mask`` (None for the others)."""
        return [
            env.reset(seed=seed, options=options) if wanted else None
            for env, seed, wanted in zip(self.envs, seeds, mask)
        ]

    def step(self, actions: Sequence[Any]) -> list[tuple]:
        """``(obs, reward, terminated, truncated, final, info)`` of each copy; where the episode ended
        ``final = {"final_obs", "final_info"}`` and obs/info are the next episode's (same-step reset)."""
        out = []
        for env, action in zip(self.envs, actions):
            obs, reward, terminated, truncated, info = env.step(action)
            final = None
            if terminated or truncated:
                final = {"final_obs": obs, "final_info": info}
                obs, info = env.reset()
            out.append((obs, reward, terminated, truncated, final, info))
        return out

    def call(self, name: str, args: tuple, kwargs: dict) -> list:
        out = []
        for env in self.envs:
            value = getattr(env, name)
            out.append(value(*args, **kwargs) if callable(value) else value)
        return out

    def set_attr(self, name: str, values: Sequence[Any]) -> None:
        for env, value in zip(self.envs, values):
            setattr(env, name, value)

    def close(self) -> None:
        for env in self.envs:
            env.close()


class RayVectorEnv(VectorEnv):
    """``len(env_fns)`` copies in Ray actors of ``vec.envs_per_actor`` copies each (see the module doc).

    :param env_fns: picklable ``() -> gym.Env`` factories, one per copy (sent to the actors).
    :param vec: the transport (``backend="ray"``): ``envs_per_actor`` (None: 1; the last actor may hold
        fewer), ``step_timeout`` (seconds an actor may take to answer a reset or step; None: wait
        forever), ``on_worker_failure``, ``max_restarts`` (Ray's, per actor; -1: unlimited), ``address``
        (the Ray cluster to join when Ray is not running yet) and the start method of env worker
        processes inside the actors (:meth:`VecConfig.worker_start_method`).
    :param seed: base of the seeds of copies reset after a restart (copy ``i``, ``r``-th restart:
        ``seed + i + r * n``; None: unseeded).
    """

    def __init__(self, env_fns: Sequence[Callable[[], Any]], vec: VecConfig, seed: int | None = None) -> None:
        from marl_lookahead.optional import init_ray

        ray = init_ray(vec.address)
        self.num_envs, per_actor = len(env_fns), vec.envs_per_actor or 1
        starts = range(0, self.num_envs, per_actor)
        self.chunks = [range(i, min(i + per_actor, self.num_envs)) for i in starts]
        self.seed, self.step_timeout, self.on_worker_failure = seed, vec.step_timeout, vec.on_worker_failure
        self.max_restarts, self.worker_restarts = vec.max_restarts, 0
        remote = ray.remote(max_restarts=vec.max_restarts, max_task_retries=0)(EnvActor)
        start_method = vec.worker_start_method()
        self.actors = [remote.remote([env_fns[i] for i in chunk], start_method) for chunk in self.chunks]
        self._closed_actors = False
        obs_space, act_space, metadata = self._get(self.actors[0].spaces.remote(), START_TIMEOUT, 0, "start")
        self.single_observation_space, self.single_action_space = obs_space, act_space
        self.observation_space = batch_space(obs_space, self.num_envs)
        self.action_space = batch_space(act_space, self.num_envs)
        self.metadata = {**metadata, "autoreset_mode": AutoresetMode.SAME_STEP}
        self.render_mode = None
        self._observations = create_empty_array(obs_space, n=self.num_envs)

    # ------------------------------------------------------------------ the VectorEnv calls
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        seeds = (
            list(seed)
            if isinstance(seed, (list, tuple))
            else [None if seed is None else seed + i for i in range(self.num_envs)]
        )
        options = dict(options or {})
        mask = options.pop("reset_mask", np.ones(self.num_envs, dtype=bool))
        refs = {
            a: actor.reset.remote([seeds[i] for i in chunk], [bool(mask[i]) for i in chunk], options or None)
            for a, (actor, chunk) in enumerate(zip(self.actors, self.chunks))
            if mask[list(chunk)].any()
        }
        results, lost = self._gather(refs, "reset")
        for a in lost:
            results[a] = self._recover(a, [seeds[i] for i in self.chunks[a]])
        infos: dict[str, Any] = {}
        obs = [None] * self.num_envs
        for a, per_copy in results.items():
            for i, result in zip(self.chunks[a], per_copy):
                if result is not None and mask[i]:
                    obs[i] = result[0]
                    infos = self._add_info(infos, result[1], i)
        previous = list(iterate(self.single_observation_space, self._observations)) if not mask.all() else []
        obs = [o if o is not None else previous[i] for i, o in enumerate(obs)]
        self._observations = concatenate(self.single_observation_space, obs, self._observations)
        return self._copy_obs(), infos

    def step(self, actions: Any):
        actions = list(iterate(self.action_space, actions))
        refs = {
            a: actor.step.remote([actions[i] for i in chunk])
            for a, (actor, chunk) in enumerate(zip(self.actors, self.chunks))
        }
        results, lost = self._gather(refs, "step")
        restarted = np.zeros(self.num_envs, dtype=bool)
        for a in lost:
            restarted[list(self.chunks[a])] = True
            resets = self._recover(a, self._restart_seeds(a))
            results[a] = [(obs, 0.0, False, True, {"final_obs": obs, "final_info": {}}, info) for obs, info in resets]
        rewards = np.zeros(self.num_envs)
        terminated, truncated = np.zeros(self.num_envs, dtype=bool), np.zeros(self.num_envs, dtype=bool)
        obs, infos = [None] * self.num_envs, {}
        for a in range(len(self.actors)):  # batched copy by copy, like SyncVectorEnv.step
            for i, (o, reward, term, trunc, final, info) in zip(self.chunks[a], results[a]):
                rewards[i], terminated[i], truncated[i], obs[i] = reward, term, trunc, o
                if final is not None:
                    infos = self._add_info(infos, final, i)
                infos = self._add_info(infos, info, i)
        self._observations = concatenate(self.single_observation_space, obs, self._observations)
        infos["worker_restarted"] = restarted
        return self._copy_obs(), rewards, terminated, truncated, infos

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        refs = {a: actor.call.remote(name, args, kwargs) for a, actor in enumerate(self.actors)}
        results = self._get_all(refs, f"call {name}")
        return tuple(value for a in range(len(self.actors)) for value in results[a])

    def get_attr(self, name: str) -> tuple[Any, ...]:
        return self.call(name)

    def set_attr(self, name: str, values: Any) -> None:
        values = list(values) if isinstance(values, (list, tuple)) else [values] * self.num_envs
        if len(values) != self.num_envs:
            raise ValueError(f"set_attr {name!r} needs one value per env ({self.num_envs}), got {len(values)}")
        refs = {
            a: actor.set_attr.remote(name, [values[i] for i in chunk])
            for a, (actor, chunk) in enumerate(zip(self.actors, self.chunks))
        }
        self._get_all(refs, f"set_attr {name}")

    def render(self) -> tuple[Any, ...]:
        return self.call("render")

    def start_methods(self) -> list[str]:
        """The multiprocessing start method in each actor."""
        import ray

        return ray.get([actor.start_method.remote() for actor in self.actors], timeout=START_TIMEOUT)

    def close_extras(self, **kwargs: Any) -> None:
        if self._closed_actors:
            return
        import ray

        self._closed_actors = True
        try:
            ray.wait([actor.close.remote() for actor in self.actors], num_returns=len(self.actors), timeout=10.0)
        finally:
            for actor in self.actors:
                ray.kill(actor, no_restart=True)

    # ------------------------------------------------------------------ faults
    def _copies(self, a: int) -> str:
        chunk = self.chunks[a]
        return f"env actor {a} (env copies {list(chunk)})"

    def _gather(self, refs: dict[int, Any], method: str) -> tuple[dict[int, Any], dict[int, str]]:
        """The actors' answers, and ``{actor: why}`` for those that died or hung (hung ones are killed so
        that Ray restarts them). Env exceptions and, with ``on_worker_failure="raise"``, lost actors
        close everything and raise."""
        import ray
        from ray.exceptions import RayActorError, RayTaskError

        ready, _ = ray.wait(list(refs.values()), num_returns=len(refs), timeout=self.step_timeout)
        ready_ids = {ref.hex() for ref in ready}
        results, lost, hung = {}, {}, []
        for a, ref in refs.items():
            if ref.hex() not in ready_ids:
                hung.append(a)
                lost[a] = f"did not answer {method} within step_timeout={self.step_timeout} s"
                ray.kill(self.actors[a], no_restart=self.on_worker_failure == "raise")
                continue
            try:
                results[a] = ray.get(ref)
            except RayTaskError as error:
                self.close()
                cause = error.cause
                if isinstance(cause, EnvWorkerError):
                    raise EnvWorkerError(str(cause), cause.index) from None
                raise EnvWorkerError(f"{self._copies(a)} raised in {method}: {cause!r}", self.chunks[a][0]) from None
            except RayActorError as error:
                lost[a] = f"died during {method} ({type(error).__name__})"
        if lost and self.on_worker_failure == "raise":
            self.close()
            copies = [i for a in lost for i in self.chunks[a]]
            reasons = "; ".join(f"{self._copies(a)} {why}" for a, why in lost.items())
            hint = " (on_worker_failure='restart' restarts such actors instead)"
            if len(hung) == len(lost):
                raise EnvTimeoutError(reasons + hint, copies)
            raise EnvWorkerError(reasons + hint, copies[0], copies)
        return results, lost

    def _recover(self, a: int, seeds: list[int | None]) -> list[tuple[Any, dict]]:
        """Wait for Ray to restart actor ``a`` (its copies are built anew) and reset its copies."""
        from ray.exceptions import RayActorError

        self.worker_restarts += 1
        chunk = self.chunks[a]
        try:
            # retried until the actor is back (Ray fails calls that reach it while it restarts)
            ref = self.actors[a].reset.options(max_task_retries=-1).remote(seeds, [True] * len(chunk), None)
            return self._get(ref, START_TIMEOUT, a, "restart")
        except RayActorError:
            self.close()
            raise EnvWorkerError(
                f"{self._copies(a)} died and could not be restarted (max_restarts={self.max_restarts} used up?)",
                chunk[0],
                list(chunk),
            ) from None

    def _restart_seeds(self, a: int) -> list[int | None]:
        return [
            None if self.seed is None else self.seed + i + self.worker_restarts * self.num_envs for i in self.chunks[a]
        ]

    def _get(self, ref: Any, timeout: float, a: int, what: str) -> Any:
        import ray
        from ray.exceptions import GetTimeoutError, RayTaskError

        try:
            return ray.get(ref, timeout=timeout)
        except GetTimeoutError:
            self.close()
            message = f"{self._copies(a)} did not {what} within {timeout} s"
            raise EnvTimeoutError(message, list(self.chunks[a])) from None
        except RayTaskError as error:
            self.close()
            raise EnvWorkerError(f"{self._copies(a)} failed to {what}: {error.cause!r}", self.chunks[a][0]) from None

    def _get_all(self, refs: dict[int, Any], method: str) -> dict[int, Any]:
        """Answers of every actor; any fault closes everything and raises (no step to mask here)."""
        import ray
        from ray.exceptions import GetTimeoutError, RayActorError, RayTaskError

        out = {}
        for a, ref in refs.items():
            try:
                out[a] = ray.get(ref, timeout=self.step_timeout)
            except (RayActorError, RayTaskError, GetTimeoutError) as error:
                self.close()
                cause = getattr(error, "cause", None) or error
                raise EnvWorkerError(f"{self._copies(a)} failed in {method}: {cause!r}", self.chunks[a][0]) from None
        return out

    def _copy_obs(self) -> Any:
        from copy import deepcopy

        return deepcopy(self._observations)
