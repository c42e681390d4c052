"""marl-lookahead: cooperative multi-agent RL with MA-MuJoCo, SB3 PPO agents and teammate lookahead.

>>> import marl_lookahead as ml
>>> env = ml.make("mamujoco/HalfCheetah-2x3-v0")
"""

from marl_lookahead.envs import EnvSpec, VecParallelEnv, list_envs, make, make_vec, register, spec

__version__ = "0.1.0"

__all__ = ["EnvSpec", "VecParallelEnv", "__version__", "list_envs", "make", "make_vec", "register", "spec"]
