"""The learned-model twin: replay buffer, dynamics ensemble, projection net and model envs."""

from marl_lookahead.model.buffer import ReplayBuffer, Transitions
from marl_lookahead.model.dynamics import DynamicsEnsemble, FitReport, ModelStep
from marl_lookahead.model.model_env import BatchedModelEnv, ModelParallelEnv
from marl_lookahead.model.model_vec_env import ModelVecEnv
from marl_lookahead.model.projection import ProjectionNet, ProjectionReport
from marl_lookahead.model.signature import ActionSpec, EnvSignature

__all__ = [
    "ActionSpec",
    "BatchedModelEnv",
    "DynamicsEnsemble",
    "EnvSignature",
    "FitReport",
    "ModelParallelEnv",
    "ModelStep",
    "ModelVecEnv",
    "ProjectionNet",
    "ProjectionReport",
    "ReplayBuffer",
    "Transitions",
]
