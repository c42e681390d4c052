"""Google Research Football academy scenarios (``gfootball``) as cooperative ``ParallelEnv``s.

Registered ids: ``grf/academy_3_vs_1_with_keeper-v0`` (3 agents), ``grf/academy_counterattack_hard-v0``
(4 agents) and ``grf/academy_corner-v0`` (11 agents); the agent counts are those of HARL's (and MAPPO's)
GRF tasks and can be changed with ``n_agents``. ``gfootball`` is optional and imported only when an env
is built (``make grf`` builds it; see the README).

- Agents ``agent_0 .. agent_{n-1}`` are the controlled left-team players. gfootball assigns the n
  controlled slots to players itself (the engine's usual player switching), so the player behind a slot
  may change during an episode. Actions: ``Discrete(19)`` each, gfootball's default action set.
- Observations: ``simple115v2`` per agent, float32 ``(115,)``: players' positions and motions (88),
  ball position, motion and owner (9), the slot's active player one-hot (11), game mode (7). They
  differ only in the active-player one-hot. ``state()`` holds each shared part once and every agent's
  active one-hot: ``[players and ball (97), game mode (7), active of agent_0 (11), ..., active of
  agent_{n-1} (11)]``, float32 ``(104 + 11 n,)`` (HARL's football state, 137 for 3 agents), and
  ``obs == state()[obs_indices(agent)]`` exactly.
- Reward: every agent gets the mean of gfootball's per-player rewards. With ``rewards="scoring"``
  (default) that is +1 when the left team scores and -1 when it concedes, the same for every player;
  with ``"scoring,checkpoints"`` the ball carrier's checkpoint bonus (0.1 per checkpoint collected on the
  way to goal) is shared out over the n agents. The per-player rewards are in
  ``infos[agent]["agent_rewards"]`` (one dict shared by all agents).
- Episode end: gfootball ends an academy episode on a goal, when the ball goes out of play, on a change
  of possession (not in ``academy_corner``), or when the scenario's clock runs out (400 steps). The clock
  running out without a goal on that step is a *truncation* (the clock is not in the observation, so a
  trainer should bootstrap there); every other end is a *termination*. On the step that ends the episode
  ``infos[agent]["score"]`` is the final ``[left, right]`` score and ``infos[agent]["success"]`` is True
  when the left team scored.
- Seeding: ``reset(seed)`` seeds a generator that draws gfootball's ``game_engine_random_seed`` for this
  and each following episode (kept in :attr:`FootballEnv.engine_seed`), so seeded runs repeat exactly
  and unseeded resets give new episodes.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead import optional
from marl_lookahead.envs.validation import check_actions
from marl_lookahead.validation import check_positive

#: The registered scenarios and their default number of agents.
SCENARIO_AGENTS = {"academy_3_vs_1_with_keeper": 3, "academy_counterattack_hard": 4, "academy_corner": 11}
REWARDS = ("scoring", "scoring,checkpoints")
N_ACTIONS = 19
OBS_DIM = 115
_SHARED, _ACTIVE, _MODE = np.arange(0, 97), np.arange(97, 108), np.arange(108, 115)  # simple115v2 layout
INSTALL_HINT = (
    "`make grf` in a marl-lookahead checkout (it installs the Debian packages and builds gfootball from "
    "source), or install those packages (see the README) and `pip install marl-lookahead[grf]`"
)


def import_gfootball() -> Any:
    """``gfootball.env``.

    :raises optional.MissingPackageError: gfootball is not installed (says how to build it).
    :raises optional.IncompatiblePackageError: installed in another version, or it fails to import.
    """
    return optional.import_module("gfootball.env", "gfootball", "GRF envs", INSTALL_HINT)


class FootballEnv(ParallelEnv):
    """One GRF academy scenario with n controlled left players as agents (see the module docstring).

    :param scenario: one of :data:`SCENARIO_AGENTS`.
    :param n_agents: controlled left players, 1 .. the scenario's team size (default: the scenario's
        entry in :data:`SCENARIO_AGENTS`).
    :param rewards: ``"scoring"`` or ``"scoring,checkpoints"``.
    """

    metadata = {"render_modes": [], "name": "grf_v0", "is_parallelizable": True}

    def __init__(
        self, scenario: str = "academy_3_vs_1_with_keeper", n_agents: int | None = None, rewards: str = "scoring"
    ) -> None:
        if scenario not in SCENARIO_AGENTS:
            raise ValueError(f"scenario must be one of {sorted(SCENARIO_AGENTS)}, got {scenario!r}")
        if rewards not in REWARDS:
            raise ValueError(f"rewards must be one of {REWARDS}, got {rewards!r}")
        n_agents = SCENARIO_AGENTS[scenario] if n_agents is None else n_agents
        check_positive("n_agents", n_agents, integer=True)
        football = import_gfootball()
        team_size = len(football.config.Config({"level": scenario}).ScenarioConfig().left_team)
        if n_agents > team_size:
            raise ValueError(f"n_agents must be at most {team_size} (the left team of {scenario}), got {n_agents}")
        from gfootball.env.wrappers import Simple115StateWrapper

        self.scenario, self.rewards = scenario, rewards
        self._to_simple115v2 = Simple115StateWrapper.convert_observation
        with warnings.catch_warnings():  # gym 0.25 warns about the old step API, which step() adapts
            warnings.filterwarnings("ignore", message=".*old step API", category=DeprecationWarning)
            self._env = football.create_environment(
                env_name=scenario,
                representation="raw",
                rewards=rewards,
                number_of_left_players_agent_controls=int(n_agents),
            )
        self._config = self._env.unwrapped._config
        self.possible_agents = [f"agent_{i}" for i in range(int(n_agents))]
        self.agents: list[str] = []
        self._obs_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self._action_spaces = {agent: spaces.Discrete(N_ACTIONS) for agent in self.possible_agents}
        n = len(self.possible_agents)
        # state() gathers the flat (n * 115) observations at _state_index: shared part (97), game mode (7),
        # then each agent's active one-hot (11); agent i's observation is state()[_obs_index[i]].
        self._state_index = np.concatenate([_SHARED, _MODE, *(i * OBS_DIM + _ACTIVE for i in range(n))])
        self._obs_index = [
            np.concatenate([np.arange(97), 104 + 11 * i + np.arange(11), 97 + np.arange(7)]) for i in range(n)
        ]
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(len(self._state_index),), dtype=np.float32)
        self._rng = np.random.default_rng()
        self.engine_seed: int | None = None
        self._obs = np.zeros((len(self.possible_agents), OBS_DIM), dtype=np.float32)
        self._score = [0, 0]

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    def state(self) -> np.ndarray:
        """The global state, float32 ``(104 + 11 n,)`` (layout in the module docstring)."""
        return self._obs.reshape(-1)[self._state_index]

    def obs_indices(self, agent: str) -> np.ndarray:
        """Indices of ``agent``'s observation in :meth:`state`: ``obs == state()[obs_indices(agent)]``."""
        return self._obs_index[self.possible_agents.index(agent)]

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.engine_seed = int(self._rng.integers(0, 2_000_000_000))
        # What a fresh gfootball env created with this seed uses (it derives the team order from it).
        self._config["game_engine_random_seed"] = self.engine_seed
        self._config["reverse_team_processing"] = bool(self.engine_seed % 2)
        raw = self._env.reset()
        self.agents = list(self.possible_agents)
        self._score = [0, 0]
        info: dict[str, Any] = {}
        return self._observe(raw), {agent: info for agent in self.agents}

    def step(self, actions: dict[str, Any]):
        """One joint step of the controlled players (gfootball's 4-tuple step, adapted)."""
        if not self.agents:
            raise ValueError("FootballEnv.step called before reset() or after the episode ended; call reset()")
        joint = check_actions(actions, self.possible_agents, self._action_spaces)
        raw, reward, done, _ = self._env.step([int(joint[agent]) for agent in self.possible_agents])
        per_player = np.atleast_1d(np.asarray(reward, dtype=np.float64))
        obs = self._observe(raw)
        score = [int(goals) for goals in raw[0]["score"]]
        info: dict[str, Any] = {"agent_rewards": dict(zip(self.possible_agents, per_player.tolist()))}
        truncated = bool(done) and raw[0]["steps_left"] <= 0 and score == self._score
        terminated = bool(done) and not truncated
        self._score = score
        agents = self.agents
        if done:
            info.update(score=score, success=score[0] > 0)
            self.agents = []
        team = float(per_player.mean())
        return (
            obs,
            {agent: team for agent in agents},
            {agent: terminated for agent in agents},
            {agent: truncated for agent in agents},
            {agent: info for agent in agents},
        )

    def close(self) -> None:
        self._env.close()

    def _observe(self, raw: list[dict]) -> dict[str, np.ndarray]:
        """simple115v2 of gfootball's raw per-player observations; also kept for :meth:`state`."""
        self._obs = np.asarray(self._to_simple115v2(raw, True), dtype=np.float32)
        return {agent: self._obs[i].copy() for i, agent in enumerate(self.possible_agents)}
