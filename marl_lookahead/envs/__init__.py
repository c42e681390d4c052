"""Environments: the registry, vectorized envs, the toy games and MA-MuJoCo (``envs.mamujoco``)."""

from marl_lookahead.envs.joint import JointEnv
from marl_lookahead.envs.registry import EnvSpec, list_envs, make, register, spec
from marl_lookahead.envs.vec_config import VecConfig
from marl_lookahead.envs.vector import VecParallelEnv, make_vec

__all__ = ["EnvSpec", "JointEnv", "VecConfig", "VecParallelEnv", "list_envs", "make", "make_vec", "register", "spec"]
