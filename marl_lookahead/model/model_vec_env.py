"""The learned-model twin as a vector env: :class:`ModelVecEnv`, what a rollout collector steps."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from marl_lookahead.envs.contract import ResetInfo, StepInfo
from marl_lookahead.model.model_env import BatchedModelEnv


class ModelVecEnv:
    """A :class:`BatchedModelEnv` in the numpy layout of the vector-env contract
    (:class:`~marl_lookahead.envs.contract.VectorEnv`): its ``batch_size`` rows are the copies.

    Shapes as the contract's, with ``n = num_envs``; finished rows restart in the same step from a
    buffer state, ``info["final_obs"]`` / ``info["final_state"]`` hold the ended trajectory's last ones.
    The model's own per-row infos (``disagreement``, ``cut_by_disagreement``, ``clipped``) arrive as
    ``(n,)`` arrays; ``info["episode_success"]`` is NaN (a model reports no success). The rows never
    carry NaN/inf (``on_non_finite="ignore"``): the batched env replaces a non-finite prediction (the
    row keeps its state, gets reward 0 and its trajectory ends truncated), ``info["non_finite"]`` flags
    those rows and :attr:`non_finite_count` counts them. Model rows have no snapshots:
    :meth:`get_env_states` raises ``ValueError``. :attr:`disagreement` keeps the mean ensemble
    disagreement of each step since the last reset.
    """

    on_non_finite = "ignore"

    def __init__(self, model_env: BatchedModelEnv) -> None:
        self.model_env = model_env
        self.possible_agents = list(model_env.possible_agents)
        self.num_envs = model_env.num_envs
        self.state_space = model_env.state_space
        self.has_action_masks = model_env.masked
        self.non_finite_count = 0
        self.disagreement: list[float] = []

    def observation_space(self, agent: str) -> spaces.Space:
        return self.model_env.observation_space(agent)

    def action_space(self, agent: str) -> spaces.Space:
        return self.model_env.action_space(agent)

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], ResetInfo]:
        """Start every row from a buffer state (reseeding the model env's generator when ``seed`` is given)."""
        obs, info = self.model_env.reset(seed=seed)
        self.disagreement = []
        info = _numpy(info)
        info["non_finite"] = np.zeros(self.num_envs, dtype=bool)
        return _numpy(obs), info

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, StepInfo]:
        obs, rewards, terminated, truncated, info = self.model_env.step(actions)
        self.disagreement.append(float(info["disagreement"].mean()))
        info = _numpy(info)
        info["episode_success"] = np.full(self.num_envs, np.nan)
        self.non_finite_count += int(info["non_finite"].sum())
        return _numpy(obs), rewards.numpy(), terminated.numpy(), truncated.numpy(), info

    def get_env_states(self) -> list[dict[str, Any]]:
        raise ValueError("the model twin's rows have no get_env_state(): a rollout starts them from buffer states")

    def set_env_states(self, snapshots: list[dict[str, Any]]) -> None:
        raise ValueError("the model twin's rows have no set_env_state(): a rollout starts them from buffer states")

    def close(self) -> None:
        """Nothing to release (the model env runs in this process)."""


def _numpy(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {key: _numpy(value) for key, value in tree.items()}
    return tree.numpy() if isinstance(tree, th.Tensor) else tree
