"""Where each agent of an MA-MuJoCo robot acts and what it observes: :class:`AgentLayout`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class AgentLayout:
    """The split of one robot among its agents, built once by :class:`~marl_lookahead.envs.mamujoco.env.MaMuJoCoEnv`
    from its scenario and read by that env and by the native vector env
    (:class:`~marl_lookahead.envs.mamujoco.vector.MaMuJoCoVecEnv`), so both step and observe alike.

    :param model: the robot's compiled MuJoCo model (shared by the copies of a vector env).
    :param frame_skip: MuJoCo steps per env step.
    :param act_index: ``{agent: int64 (d_i,)}``: the agent's entries of the single-agent action vector.
    :param action_low: ``(nu,)`` float64 lower bounds of the single-agent action (the actuator ranges).
    :param action_high: ``(nu,)`` float64 upper bounds.
    :param obs_index: ``{agent: int64 (o_i,)}``: ``obs_mode="local"``: the agent's observation is
        ``state[obs_index[agent]]``; ``{}`` in global mode.
    :param onehots: ``{agent: (n_agents,)}``: ``obs_mode="global"``: the observation is the state followed
        by the agent's one-hot id; None in local mode.
    """

    model: mujoco.MjModel
    frame_skip: int
    act_index: Mapping[str, np.ndarray]
    action_low: np.ndarray
    action_high: np.ndarray
    obs_index: Mapping[str, np.ndarray]
    onehots: Mapping[str, np.ndarray] | None
