"""The model-twin stub envs of ``stubs.py`` are valid ParallelEnvs.

``LinearEnv``: 4-D linear dynamics, heterogeneous Box actions, local observations that are nonlinear
functions of the state (no ``obs_indices``) and a state-based termination rule it does not expose
(no ``is_terminal``). ``GatherEnv``: the same dynamics, with observations that are gathers of the
state (``obs_indices``) and an ``is_terminal``.
"""

import numpy as np
from pettingzoo.test import parallel_api_test

from stubs import GatherEnv, LinearEnv


def test_stub_envs_are_valid_parallel_envs():
    for env in (LinearEnv(), GatherEnv()):
        parallel_api_test(env, num_cycles=50)
        obs, _ = env.reset(seed=1)
        assert obs["agent_0"].shape == (2,) and obs["agent_1"].shape == (3,)


def test_gather_env_obs_are_state_gathers():
    env = GatherEnv()
    env.reset(seed=2)
    env.step({"agent_0": np.ones(2, np.float32), "agent_1": -np.ones(1, np.float32)})
    for agent in env.possible_agents:
        np.testing.assert_array_equal(env.observe(agent), env.state()[env.obs_indices(agent)])
