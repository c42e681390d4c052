"""Training: SB3 PPO agents as IPPO / MAPPO / HAPPO with a centralized critic, optionally with the
paper's teammate lookahead (Algorithm 1; Algorithm 2 with HAPPO)."""

from marl_lookahead.algos.critic import CentralCritic, ValueNorm
from marl_lookahead.algos.lookahead_config import (
    AutoScale,
    ExperimentalLevers,
    LookaheadConfig,
    ProbeConfig,
    TwinConfig,
)
from marl_lookahead.algos.policies import agent_models, check_models, clone_models
from marl_lookahead.algos.presets import preset_envs, presets
from marl_lookahead.algos.returns import gae, vtrace
from marl_lookahead.algos.rollout import AgentBatch, RolloutBatch, RolloutCollector, evaluate_policies
from marl_lookahead.algos.trainer import Trainer
from marl_lookahead.algos.update import NonFiniteError, OffPolicyConfig, UpdateConfig, UpdateStats, update_in_place

__all__ = [
    "AgentBatch",
    "AutoScale",
    "CentralCritic",
    "ExperimentalLevers",
    "LookaheadConfig",
    "NonFiniteError",
    "OffPolicyConfig",
    "ProbeConfig",
    "RolloutBatch",
    "RolloutCollector",
    "Trainer",
    "TwinConfig",
    "UpdateConfig",
    "UpdateStats",
    "ValueNorm",
    "agent_models",
    "check_models",
    "clone_models",
    "evaluate_policies",
    "gae",
    "preset_envs",
    "presets",
    "update_in_place",
    "vtrace",
]
