"""marl-lookahead: cooperative multi-agent RL with MA-MuJoCo, SB3 PPO agents and teammate lookahead.

>>> import marl_lookahead as ml
>>> env = ml.make("mamujoco/HalfCheetah-2x3-v0")
>>> models = ml.agent_models("mamujoco/HalfCheetah-2x3-v0")
>>> trainer = ml.Trainer("mamujoco/HalfCheetah-2x3-v0", models, algo="happo", n_envs=8, seed=0)

The env functions import nothing heavy; the training names (which import torch and
Stable-Baselines3) and the ``model`` subpackage load on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

from marl_lookahead.envs import EnvSpec, VecConfig, VecParallelEnv, list_envs, make, make_vec, register, spec

__version__ = "0.1.0"

_LAZY = {
    "Trainer": "marl_lookahead.algos",
    "LookaheadConfig": "marl_lookahead.algos",
    "AutoScale": "marl_lookahead.algos",
    "TwinConfig": "marl_lookahead.algos",
    "ProbeConfig": "marl_lookahead.algos",
    "ExperimentalLevers": "marl_lookahead.algos",
    "OffPolicyConfig": "marl_lookahead.algos",
    "agent_models": "marl_lookahead.algos",
    "presets": "marl_lookahead.algos",
    "preset_envs": "marl_lookahead.algos",
    "NonFiniteError": "marl_lookahead.algos",
    "UpdateConfig": "marl_lookahead.algos",
    "update": "marl_lookahead.algos",
    "clone_models": "marl_lookahead.algos",
    "model": "marl_lookahead.model",
    "sweep": "marl_lookahead.sweep",
}

__all__ = [
    "EnvSpec",
    "VecConfig",
    "VecParallelEnv",
    "__version__",
    "list_envs",
    "make",
    "make_vec",
    "register",
    "spec",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'marl_lookahead' has no attribute {name!r}")
    module = importlib.import_module(_LAZY[name])
    value = module if name in ("model", "sweep") else getattr(module, name)  # ml.sweep(spec): a callable module
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
