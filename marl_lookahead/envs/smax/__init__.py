"""SMAX: jaxmarl's JAX re-implementation of SMAC battles (allies learn, the enemy is scripted).

``SMAXEnv`` is the PettingZoo ``ParallelEnv`` of one battle; ``SMAXVecEnv`` steps many copies in one
jitted, vmapped call (``make_vec("smax/3m-v0", n)`` picks it). Importing this package does not import
jax; building an env does (``pip install 'marl-lookahead[smax]'``).
"""

from marl_lookahead.envs.smax.core import ENV_OPTIONS, MAPS
from marl_lookahead.envs.smax.env import SMAXEnv
from marl_lookahead.envs.smax.vector import SMAXVecEnv

__all__ = ["ENV_OPTIONS", "MAPS", "SMAXEnv", "SMAXVecEnv"]
