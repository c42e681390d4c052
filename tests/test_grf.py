"""GRF envs against gfootball used directly (needs gfootball: `make grf`, then `make test-grf`)."""

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import parallel_api_test, parallel_seed_test

import marl_lookahead as ml

football = pytest.importorskip(
    "gfootball.env", reason="gfootball is not installed; build it with `make grf`, then run `make test-grf`"
)

ENV_ID = "grf/academy_3_vs_1_with_keeper-v0"


def _direct(engine_seed, rewards="scoring", scenario="academy_3_vs_1_with_keeper", n_agents=3):
    return football.create_environment(
        env_name=scenario,
        representation="simple115v2",
        rewards=rewards,
        number_of_left_players_agent_controls=n_agents,
        other_config_options={"game_engine_random_seed": engine_seed},
    )


@pytest.mark.parametrize("env_id", sorted(ml.list_envs("grf")))
def test_pettingzoo_api(env_id):
    assert len(ml.list_envs("grf")) == 3
    parallel_api_test(ml.make(env_id), num_cycles=40)
    parallel_seed_test(lambda: ml.make(env_id), num_cycles=40)


def test_spaces_and_state():
    env = ml.make("grf/academy_counterattack_hard-v0")
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2", "agent_3"]
    assert env.action_space("agent_3") == spaces.Discrete(19)
    assert env.observation_space("agent_0") == spaces.Box(-np.inf, np.inf, (115,), np.float32)
    assert env.state_space.shape == (104 + 4 * 11,)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        assert env.state_space.contains(env.state())
        for agent in env.possible_agents:
            np.testing.assert_array_equal(obs[agent], env.state()[env.obs_indices(agent)])
        obs, *_ = env.step({agent: 5 for agent in env.possible_agents})
    env.close()


def _scoring_attack(step, agent_index):
    """Sprint, run right, then shoot: scores in 3 vs 1 from reset(seed=0) (found by search)."""
    return 13 if step == 0 else 5 if step < 20 else 12


def _play(env, policy, seed):
    """One episode of ``policy(step, agent_index)``; the last step's outputs and the episode length."""
    env.reset(seed=seed)
    steps = 0
    while env.agents:
        out = env.step({a: policy(steps, i) for i, a in enumerate(env.possible_agents)})
        steps += 1
    return out, steps


@pytest.mark.parametrize("rewards", ["scoring", "scoring,checkpoints"])
def test_matches_gfootball_directly_and_flags_success(rewards):
    ours = ml.make(ENV_ID, rewards=rewards)
    obs, infos = ours.reset(seed=0)
    assert infos["agent_0"] == {}
    direct = _direct(ours.engine_seed, rewards)
    obs_direct = direct.reset()
    done, step, returns = False, 0, 0.0
    while not done:
        np.testing.assert_array_equal(np.stack([obs[a] for a in ours.possible_agents]), obs_direct)
        joint = [_scoring_attack(step, i) for i in range(3)]
        obs, rewards_, terminations, truncations, infos = ours.step(dict(zip(ours.possible_agents, joint)))
        obs_direct, reward_direct, done, _ = direct.step(joint)
        assert list(rewards_.values()) == pytest.approx([float(np.mean(reward_direct))] * 3)
        assert list(infos["agent_1"]["agent_rewards"].values()) == pytest.approx(reward_direct.tolist())
        assert (terminations["agent_2"] or truncations["agent_2"]) == done == (ours.agents == [])
        assert ("success" in infos["agent_0"]) == done
        returns += rewards_["agent_0"]
        step += 1
    np.testing.assert_array_equal(np.stack([obs[a] for a in ours.possible_agents]), obs_direct)
    assert all(terminations.values()) and not any(truncations.values())
    assert infos["agent_0"]["success"] is True and infos["agent_2"]["score"] == [1, 0]
    assert returns > 1.0 if rewards == "scoring,checkpoints" else returns == 1.0
    ours.close()
    direct.close()


def test_own_goal_is_no_success():
    (_, rewards, terminations, truncations, infos), _ = _play(ml.make(ENV_ID), lambda step, i: 1, seed=0)
    assert infos["agent_0"]["score"] == [0, 1] and infos["agent_0"]["success"] is False
    assert rewards == {agent: -1.0 for agent in rewards}
    assert all(terminations.values()) and not any(truncations.values())


def test_clock_running_out_is_a_truncation():
    env = ml.make("grf/academy_corner-v0")
    assert len(env.possible_agents) == 11
    (_, rewards, terminations, truncations, infos), steps = _play(env, lambda step, i: 1, seed=0)
    assert steps == 401
    assert all(truncations.values()) and not any(terminations.values())
    assert infos["agent_10"]["success"] is False and infos["agent_10"]["score"] == [0, 0]


def _cyclic(step, agent_index):
    return (7 * step + 3 * agent_index) % 19


def test_seeding():
    env, other = ml.make(ENV_ID), ml.make(ENV_ID)
    seeds = [[e.reset(seed=5) and e.engine_seed, e.reset() and e.engine_seed] for e in (env, other)]
    assert seeds[0] == seeds[1] and seeds[0][0] != seeds[0][1]  # unseeded resets go on reproducibly
    (obs_a, *_), steps_a = _play(env, _cyclic, seed=2)
    (obs_b, *_), steps_b = _play(other, _cyclic, seed=2)
    (obs_c, *_), steps_c = _play(other, _cyclic, seed=3)
    assert steps_a == steps_b
    np.testing.assert_array_equal(obs_a["agent_1"], obs_b["agent_1"])
    assert steps_a != steps_c or not np.array_equal(obs_a["agent_1"], obs_c["agent_1"])


@pytest.mark.parametrize(
    "bad, message",
    [(19, r"\[0, 19\).*got 19"), (-1, r"\[0, 19\)"), (2.5, r"\[0, 19\)"), (np.array([1, 2]), r"\[0, 19\)")],
)
def test_bad_actions(bad, message):
    env = ml.make(ENV_ID)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=f"'agent_1'.*{message}"):
        env.step({"agent_0": 0, "agent_1": bad, "agent_2": 0})
    with pytest.raises(ValueError, match=r"missing: \['agent_2'\]"):
        env.step({"agent_0": 0, "agent_1": 0})


def test_step_needs_reset_and_n_agents_is_bounded():
    env = ml.make(ENV_ID, n_agents=1)
    with pytest.raises(ValueError, match="reset"):
        env.step({"agent_0": 0})
    (_, rewards, *_), _ = _play(env, lambda step, i: 0, seed=0)
    assert env.possible_agents == ["agent_0"] and env.state_space.shape == (115,)
    with pytest.raises(ValueError, match="reset"):
        env.step({"agent_0": 0})
    with pytest.raises(ValueError, match="n_agents must be at most 4 .*academy_3_vs_1_with_keeper.*got 5"):
        ml.make(ENV_ID, n_agents=5)


def test_make_vec_reports_success():
    with ml.make_vec(ENV_ID, n_envs=2, seed=0) as vec:
        obs, info = vec.reset()
        assert obs["agent_0"].shape == (2, 115) and info["state"].shape == (2, 137)
        first_success = {}  # copy -> success flag of its first episode
        for step in range(300):
            actions = {a: np.full(2, _scoring_attack(step, i)) for i, a in enumerate(vec.possible_agents)}
            _, rewards, terminated, truncated, info = vec.step(actions)
            np.testing.assert_array_equal(np.isnan(info["episode_success"]), ~info["done"])
            for copy in np.flatnonzero(info["done"]):
                first_success.setdefault(int(copy), info["episode_success"][copy])
            if len(first_success) == 2:
                break
        assert first_success[0] == 1.0  # copy 0 plays the episode of reset(seed=0), which scores
