"""Small shared test helpers."""

import numpy as np


class Spaces:
    """Per-agent spaces without an env."""

    def __init__(self, obs, act):
        self.possible_agents = list(obs)
        self._obs, self._act = obs, act

    def observation_space(self, agent):
        return self._obs[agent]

    def action_space(self, agent):
        return self._act[agent]


def assert_copy_matches(step, i, agents, reference):
    """Copy ``i`` of a vector env's ``step`` (obs, rewards, terminated, truncated, info) equals the
    hand-stepped single env's ``reference`` (obs, state, reward, terminated, truncated, final_obs,
    final_state)."""
    obs, rewards, terminated, truncated, info = step
    o, state, r, te, tr, final_obs, final_state = reference
    assert rewards[i] == r and terminated[i] == te and truncated[i] == tr
    np.testing.assert_array_equal(info["state"][i], state)
    np.testing.assert_array_equal(info["final_state"][i], final_state)
    for agent in agents:
        np.testing.assert_array_equal(obs[agent][i], o[agent])
        np.testing.assert_array_equal(info["final_obs"][agent][i], final_obs[agent])
