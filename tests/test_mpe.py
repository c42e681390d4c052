import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import parallel_api_test, parallel_seed_test

import marl_lookahead as ml

simple_spread_v3 = pytest.importorskip(
    "mpe2.simple_spread_v3", reason="mpe2 is not installed (pip install marl-lookahead[mpe])"
)

IDS = ["mpe/simple_spread-v3", "mpe/simple_spread-continuous-v3"]


@pytest.mark.parametrize("env_id", IDS)
def test_pettingzoo_api(env_id):
    parallel_api_test(ml.make(env_id), num_cycles=30)
    parallel_seed_test(lambda: ml.make(env_id), num_cycles=30)


@pytest.mark.parametrize("continuous", [False, True])
def test_matches_mpe2_and_sums_its_rewards(continuous):
    kwargs = dict(N=4, local_ratio=0.3, max_cycles=12, continuous_actions=continuous)
    ours = ml.make("mpe/simple_spread-v3", **kwargs)
    direct = simple_spread_v3.parallel_env(**kwargs)
    obs, infos = ours.reset(seed=3)
    obs_direct, _ = direct.reset(seed=3)
    rng = np.random.default_rng(0)
    steps = 0
    while ours.agents:
        for agent in ours.possible_agents:
            np.testing.assert_array_equal(obs[agent], obs_direct[agent])
        np.testing.assert_array_equal(ours.state(), direct.state())
        if continuous:
            actions = {a: rng.uniform(0.0, 1.0, 5).astype(np.float32) for a in ours.possible_agents}
        else:
            actions = {a: int(rng.integers(5)) for a in ours.possible_agents}
        obs, rewards, terminations, truncations, infos = ours.step(actions)
        obs_direct, rewards_direct, terminations_direct, truncations_direct, _ = direct.step(actions)
        team = sum(rewards_direct[a] for a in direct.possible_agents)
        assert len(set(rewards.values())) == 1
        assert rewards["agent_0"] == pytest.approx(team, abs=1e-12)
        assert infos["agent_3"]["agent_rewards"] == pytest.approx(dict(rewards_direct), abs=1e-12)
        assert terminations == terminations_direct and truncations == truncations_direct
        steps += 1
    assert steps == 12 and all(truncations.values()) and not any(terminations.values())
    for agent in ours.possible_agents:
        np.testing.assert_array_equal(obs[agent], obs_direct[agent])


def test_state_gathers_every_observation():
    env = ml.make("mpe/simple_spread-v3", N=3)
    assert env.state_space.shape == (3 * 18,)
    obs, _ = env.reset(seed=1)
    for _ in range(3):
        state = env.state()
        assert env.state_space.contains(state)
        for agent in env.possible_agents:
            np.testing.assert_array_equal(obs[agent], state[env.obs_indices(agent)])
        obs, *_ = env.step({a: 4 for a in env.possible_agents})


def test_spaces():
    discrete = ml.make("mpe/simple_spread-v3")
    continuous = ml.make("mpe/simple_spread-continuous-v3", N=2)
    assert discrete.possible_agents == ["agent_0", "agent_1", "agent_2"]
    assert discrete.action_space("agent_2") == spaces.Discrete(5)
    assert continuous.possible_agents == ["agent_0", "agent_1"]
    assert continuous.action_space("agent_1") == spaces.Box(0.0, 1.0, (5,), np.float32)
    assert continuous.observation_space("agent_0").shape == (12,)


def test_continuous_actions_are_clipped_to_the_box():
    clipped, raw = ml.make("mpe/simple_spread-continuous-v3"), ml.make("mpe/simple_spread-continuous-v3")
    clipped.reset(seed=5)
    raw.reset(seed=5)
    outside = {a: np.array([-3.0, 2.0, 0.5, 7.0, -1.0], np.float32) for a in raw.possible_agents}
    inside = {a: np.clip(action, 0.0, 1.0) for a, action in outside.items()}
    obs_outside, *_ = raw.step(outside)
    obs_inside, *_ = clipped.step(inside)
    for agent in raw.possible_agents:
        np.testing.assert_array_equal(obs_outside[agent], obs_inside[agent])


@pytest.mark.parametrize(
    "env_id, bad, message",
    [
        ("mpe/simple_spread-v3", 5, r"'agent_1'.*\[0, 5\).*got 5"),
        ("mpe/simple_spread-v3", -1, r"'agent_1'.*\[0, 5\)"),
        ("mpe/simple_spread-v3", 1.5, r"'agent_1'.*\[0, 5\)"),
        ("mpe/simple_spread-continuous-v3", np.zeros(4), r"'agent_1'.*shape \(5,\)"),
        ("mpe/simple_spread-continuous-v3", np.full(5, np.nan), r"'agent_1'.*finite"),
    ],
)
def test_bad_actions(env_id, bad, message):
    env = ml.make(env_id)
    env.reset(seed=0)
    good = env.action_space("agent_0").sample()
    with pytest.raises(ValueError, match=message):
        env.step({"agent_0": good, "agent_1": bad, "agent_2": good})
    with pytest.raises(ValueError, match=r"missing: \['agent_2'\]"):
        env.step({"agent_0": good, "agent_1": good})


def test_step_needs_reset():
    env = ml.make("mpe/simple_spread-v3", max_cycles=1)
    with pytest.raises(ValueError, match="reset"):
        env.step({a: 0 for a in env.possible_agents})
    env.reset(seed=0)
    env.step({a: 0 for a in env.possible_agents})
    with pytest.raises(ValueError, match="reset"):
        env.step({a: 0 for a in env.possible_agents})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"N": 0}, "N must be a positive integer, got 0"),
        ({"max_cycles": 2.5}, "max_cycles must be a positive integer, got 2.5"),
        ({"local_ratio": 1.5}, r"local_ratio must be a number in \[0, 1\], got 1.5"),
        ({"continuous_actions": "yes"}, "continuous_actions must be True or False"),
        ({"render_mode": "video"}, "render_mode must be None or one of"),
    ],
)
def test_bad_kwargs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ml.make("mpe/simple_spread-v3", **kwargs)


def test_make_vec_steps_and_resets_together():
    with ml.make_vec("mpe/simple_spread-v3", n_envs=3, seed=0, max_cycles=4) as vec:
        obs, info = vec.reset()
        assert obs["agent_0"].shape == (3, 18) and info["state"].shape == (3, 54)
        first, _ = ml.make("mpe/simple_spread-v3").reset(seed=1)
        np.testing.assert_array_equal(obs["agent_2"][1], first["agent_2"])  # copy 1 is seeded with 0 + 1
        for step in range(4):
            actions = {a: np.full(3, step % 5) for a in vec.possible_agents}
            obs, rewards, terminated, truncated, info = vec.step(actions)
            per_agent = (info["final_info"] if step == 3 else info)["team"]["agent_rewards"]
            assert per_agent["agent_0"].shape == (3,)
            np.testing.assert_allclose(rewards, sum(per_agent[a] for a in vec.possible_agents), atol=1e-12)
            assert not terminated.any() and truncated.all() == (step == 3)
