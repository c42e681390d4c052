"""Vectorized multi-agent envs on gymnasium's ``SyncVectorEnv`` / ``AsyncVectorEnv``.

A :class:`JointEnv` adapter turns one PettingZoo ``ParallelEnv`` into a single-agent ``gym.Env`` whose
observation is ``{"obs": {agent: obs}, "state": state}`` and whose action is ``{agent: action}``;
gymnasium then batches, auto-resets (in the same step) and, for the async backend, runs the copies in
worker processes. :class:`VecParallelEnv` hands the batch back in the multi-agent layout a trainer wants.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
from pettingzoo import ParallelEnv

BACKENDS = ("sync", "async")


class JointEnv(gym.Env):
    """One ``ParallelEnv`` seen as a ``gym.Env`` with Dict observation and action spaces.

    The reward is the shared team reward. All agents must end their episode together. The info is
    ``{"team": info}`` when every agent got the very same info dict (cooperative envs such as MA-MuJoCo
    share one), else ``{"agents": {agent: info}}``; batching one shared dict instead of one per agent
    keeps the vectorized step cheap.
    """

    def __init__(self, env: ParallelEnv) -> None:
        self.env = env
        self.agents = list(env.possible_agents)
        self.observation_space = spaces.Dict(
            {
                "obs": spaces.Dict({agent: env.observation_space(agent) for agent in self.agents}),
                "state": env.state_space,
            }
        )
        self.action_space = spaces.Dict({agent: env.action_space(agent) for agent in self.agents})
        self.metadata = getattr(env, "metadata", {})
        self.render_mode = getattr(env, "render_mode", None)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return {"obs": obs, "state": self.env.state()}, self._joint_info(infos)

    def step(self, action: dict[str, Any]):
        obs, rewards, terminations, truncations, infos = self.env.step(action)
        first = self.agents[0]
        terminated, truncated = terminations[first], truncations[first]
        if any(terminations[a] != terminated or truncations[a] != truncated for a in self.agents):
            raise ValueError(
                f"agents ended their episode at different steps (terminations={terminations}, "
                f"truncations={truncations}); vectorized envs need episodes that end for all agents together"
            )
        return (
            {"obs": obs, "state": self.env.state()},
            float(rewards[first]),
            bool(terminated),
            bool(truncated),
            self._joint_info(infos),
        )

    def _joint_info(self, infos: dict[str, dict]) -> dict[str, dict]:
        shared = infos[self.agents[0]]
        if all(infos[agent] is shared for agent in self.agents):
            return {"team": shared}
        return {"agents": infos}

    @property
    def env_state(self) -> dict[str, Any]:
        """The wrapped env's snapshot (see :meth:`VecParallelEnv.get_env_states`)."""
        return _snapshot_method(self.env, "get_env_state")()

    @env_state.setter
    def env_state(self, snapshot: dict[str, Any]) -> None:
        _snapshot_method(self.env, "set_env_state")(snapshot)

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def _snapshot_method(env: ParallelEnv, name: str) -> Callable:
    method = getattr(env, name, None)
    if method is None:
        raise ValueError(
            f"{type(env).__name__} has no {name}(); exact mid-episode resume needs envs with "
            "get_env_state()/set_env_state() (MA-MuJoCo and the toy games have them)"
        )
    return method


class VecParallelEnv:
    """``n`` copies of a cooperative ``ParallelEnv`` stepped together.

    Shapes: observations ``{agent: (n, *obs_shape)}``, actions ``{agent: (n, *act_shape)}`` (Discrete:
    ``(n,)`` ints), rewards/terminated/truncated ``(n,)``, states ``(n, S)``. Episodes auto-reset in the
    step that ends them: the returned obs/state are the new episode's, and ``info["final_obs"]`` /
    ``info["final_state"]`` hold the last obs/state of the episode that just ended (equal to the
    returned ones where nothing ended). ``info["done"]`` is ``terminated | truncated``. The envs' own
    infos arrive batched by gymnasium under ``info["team"]`` (one info dict shared by all agents) or
    ``info["agents"][agent]`` (see :class:`JointEnv`).
    """

    def __init__(self, env_fns: list[Callable[[], ParallelEnv]], backend: str = "sync", seed: int | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        probe = env_fns[0]()
        self.possible_agents = list(probe.possible_agents)
        self._observation_spaces = {a: probe.observation_space(a) for a in self.possible_agents}
        self._action_spaces = {a: probe.action_space(a) for a in self.possible_agents}
        self.state_space = probe.state_space
        probe.close()
        joint_fns = [_JointFactory(fn) for fn in env_fns]
        vector_cls = SyncVectorEnv if backend == "sync" else AsyncVectorEnv
        self.backend = backend
        self._vec = vector_cls(joint_fns, autoreset_mode=AutoresetMode.SAME_STEP)
        self.num_envs = len(env_fns)
        self._seed = seed

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset every copy; copy ``i`` is seeded with ``seed + i`` (default: the constructor's seed)."""
        seed = self._seed if seed is None else seed
        observation, info = self._vec.reset(seed=seed)
        info["state"] = observation["state"]
        return observation["obs"], info

    def step(self, actions: dict[str, np.ndarray]):
        missing = [agent for agent in self.possible_agents if agent not in actions]
        if missing:
            raise ValueError(f"actions are missing agents {missing}; expected keys {self.possible_agents}")
        observation, rewards, terminated, truncated, info = self._vec.step(actions)
        obs, state = observation["obs"], observation["state"]
        done = terminated | truncated
        final_obs = {agent: value.copy() for agent, value in obs.items()}
        final_state = state.copy()
        for i in np.flatnonzero(done):
            last = info["final_obs"][i]
            final_state[i] = last["state"]
            for agent in self.possible_agents:
                final_obs[agent][i] = last["obs"][agent]
        info.update(state=state, final_obs=final_obs, final_state=final_state, done=done)
        return obs, rewards, terminated, truncated, info

    def get_env_states(self) -> list[dict[str, Any]]:
        """One snapshot per copy (physics, RNG and step counter), from which
        :meth:`set_env_states` continues every episode exactly where it was."""
        return list(self._vec.get_attr("env_state"))

    def set_env_states(self, snapshots: list[dict[str, Any]]) -> None:
        """Restore the copies from :meth:`get_env_states` (call after :meth:`reset`)."""
        if len(snapshots) != self.num_envs:
            raise ValueError(f"snapshots must hold one entry per env ({self.num_envs}), got {len(snapshots)}")
        self._vec.set_attr("env_state", list(snapshots))

    def render(self):
        return self._vec.render()

    def close(self) -> None:
        self._vec.close()

    def __enter__(self) -> "VecParallelEnv":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _JointFactory:
    """Picklable ``() -> JointEnv`` (the async backend sends factories to worker processes)."""

    def __init__(self, env_fn: Callable[[], ParallelEnv]) -> None:
        self.env_fn = env_fn

    def __call__(self) -> JointEnv:
        return JointEnv(self.env_fn())


class _RegisteredEnvFactory:
    """Picklable ``() -> make(env_id, **kwargs)``."""

    def __init__(self, env_id: str, kwargs: dict[str, Any]) -> None:
        self.env_id, self.kwargs = env_id, kwargs

    def __call__(self) -> ParallelEnv:
        from marl_lookahead.envs.registry import make

        return make(self.env_id, **self.kwargs)


def make_vec(
    env_id: str, n_envs: int, backend: str = "sync", seed: int | None = None, **env_kwargs: Any
) -> VecParallelEnv:
    """``n_envs`` copies of the registered env ``env_id`` on the ``"sync"`` or ``"async"`` backend.

    ``seed`` seeds copy ``i`` with ``seed + i`` at the first :meth:`VecParallelEnv.reset`; ``env_kwargs``
    go to :func:`marl_lookahead.make`.
    """
    if not isinstance(n_envs, (int, np.integer)) or isinstance(n_envs, bool) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
    from marl_lookahead.envs.registry import spec

    spec(env_id)  # unknown ids fail here, in the caller's process, with the close matches
    factory = _RegisteredEnvFactory(env_id, env_kwargs)
    return VecParallelEnv([factory] * int(n_envs), backend=backend, seed=seed)
