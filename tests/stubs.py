"""Small shared test helpers."""


class Spaces:
    """Per-agent spaces without an env."""

    def __init__(self, obs, act):
        self.possible_agents = list(obs)
        self._obs, self._act = obs, act

    def observation_space(self, agent):
        return self._obs[agent]

    def action_space(self, agent):
        return self._act[agent]
