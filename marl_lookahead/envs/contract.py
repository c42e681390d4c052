"""The vector-env contract: what every backend of :func:`~marl_lookahead.envs.make_vec` gives a trainer.

:class:`VectorEnv` is implemented by :class:`~marl_lookahead.envs.vector.VecParallelEnv` (backends
``"sync"``, ``"async"`` and ``"ray"``), the native MA-MuJoCo vector env
(:class:`~marl_lookahead.envs.mamujoco.vector.MaMuJoCoVecEnv`), SMAX's jitted one
(:class:`~marl_lookahead.envs.smax.SMAXVecEnv`) and the learned-model twin's numpy form
(:class:`~marl_lookahead.model.ModelVecEnv`, what the lookahead's rollouts step); the rollout collector
and the trainer use only what is declared here. ``tests/test_vector_contract.py`` runs one conformance
test against each. Shapes, with ``n = num_envs``: observations ``{agent: (n, *obs_shape)}``,
actions ``{agent: (n, *act_shape)}`` (Discrete: ``(n,)`` ints), rewards / terminated / truncated ``(n,)``,
states ``(n, S)``. Episodes auto-reset in the step that ends them: the returned obs / state are the new
episode's and :class:`StepInfo` holds the ended one's last obs / state.
"""

from __future__ import annotations

from typing import Any, NotRequired, Protocol, TypedDict, runtime_checkable

import numpy as np
from gymnasium import spaces


class ResetInfo(TypedDict):
    """The info of :meth:`VectorEnv.reset` (backends may add their envs' own batched infos)."""

    state: np.ndarray  # (n, S) global state of each copy
    non_finite: np.ndarray  # (n,) bool: the copy's obs or state held NaN/inf
    action_masks: NotRequired[dict[str, np.ndarray]]  # {agent: (n, A) bool}, envs with action masks


class StepInfo(ResetInfo):
    """The info of :meth:`VectorEnv.step` (backends may add their envs' own batched infos)."""

    final_obs: dict[str, np.ndarray]  # {agent: (n, *obs_shape)} last obs of an ended episode, else obs
    final_state: np.ndarray  # (n, S) last state of an ended episode, else the state
    done: np.ndarray  # (n,) bool: terminated | truncated
    episode_success: np.ndarray  # (n,) float: the ended episode's success flag, NaN where none
    worker_restarted: NotRequired[np.ndarray]  # (n,) bool, backend "ray": the copy's actor was restarted


STEP_INFO_KEYS = ("state", "non_finite", "final_obs", "final_state", "done", "episode_success")


@runtime_checkable
class VectorEnv(Protocol):
    """``num_envs`` copies of a cooperative multi-agent env stepped together (see the module)."""

    possible_agents: list[str]
    num_envs: int
    state_space: spaces.Space
    has_action_masks: bool
    on_non_finite: str
    non_finite_count: int

    def observation_space(self, agent: str) -> spaces.Space:
        """One copy's observation space of ``agent``."""

    def action_space(self, agent: str) -> spaces.Space:
        """One copy's action space of ``agent``."""

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], ResetInfo]:
        """Reset every copy; copy ``i`` is seeded ``seed + i``."""

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, StepInfo]:
        """``(obs, rewards, terminated, truncated, info)``; ended copies auto-reset."""

    def get_env_states(self) -> list[dict[str, Any]]:
        """Each copy's snapshot (``ValueError`` where the env has no ``get_env_state``)."""

    def set_env_states(self, snapshots: list[dict[str, Any]]) -> None:
        """Put each copy in a :meth:`get_env_states` snapshot."""

    def close(self) -> None:
        """Release the copies (worker processes, actors, threads)."""
