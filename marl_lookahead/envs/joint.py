"""One PettingZoo ``ParallelEnv`` as a single-agent ``gym.Env`` (what gymnasium's vector envs batch)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead.envs.errors import EnvWorkerError


class JointEnv(gym.Env):
    """One ``ParallelEnv`` seen as a ``gym.Env`` with Dict observation and action spaces.

    The reward is the shared team reward. All agents must end their episode together. The info is
    ``{"team": info}`` when every agent got the very same info dict (cooperative envs such as MA-MuJoCo
    share one), else ``{"agents": {agent: info}}``; batching one shared dict instead of one per agent
    keeps the vectorized step cheap. An exception of the wrapped env in ``reset``/``step`` is re-raised as
    :class:`EnvWorkerError` naming copy ``index`` and the original exception.
    """

    def __init__(self, env: ParallelEnv, index: int = 0) -> None:
        self.env, self.index = env, index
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
        try:
            obs, infos = self.env.reset(seed=seed, options=options)
            return {"obs": obs, "state": self.env.state()}, self._joint_info(infos)
        except Exception as error:
            raise self._fault("reset", error) from error

    def step(self, action: dict[str, Any]):
        try:
            return self._step(action)
        except Exception as error:
            raise self._fault("step", error) from error

    def _fault(self, what: str, error: Exception) -> EnvWorkerError:
        message = f"env {self.index} raised {type(error).__name__} in {what}: {error}"
        return EnvWorkerError(message, self.index)

    def _step(self, action: dict[str, Any]):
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
        raise no_snapshots(type(env).__name__, name)
    return method


def no_snapshots(env_name: str, name: str) -> ValueError:
    return ValueError(
        f"{env_name} has no {name}(); exact mid-episode resume needs envs with "
        "get_env_state()/set_env_state() (MA-MuJoCo and the toy games have them)"
    )
