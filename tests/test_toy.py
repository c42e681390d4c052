import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import marl_lookahead as ml
from marl_lookahead.envs.toy import CookPurchaser, MaskedLanes, TwoVariable, reward_two_variable


@pytest.mark.parametrize("env_id", ["toy/TwoVariable-v0", "toy/CookPurchaser-v0"])
def test_pettingzoo_api(env_id):
    parallel_api_test(ml.make(env_id), num_cycles=5)
    parallel_seed_test(lambda: ml.make(env_id), num_cycles=5)


def test_two_variable_reward_and_optimum():
    env = TwoVariable()
    env.reset(seed=0)
    _, rewards, terminations, truncations, _ = env.step(
        {"agent_0": np.array([1.0], np.float32), "agent_1": np.array([1.0], np.float32)}
    )
    assert rewards == {"agent_0": 4.0, "agent_1": 4.0}
    assert all(terminations.values()) and not any(truncations.values())
    assert env.agents == []
    grid = np.linspace(0.0, 1.0, 101)
    a0, a1 = np.meshgrid(grid, grid, indexing="ij")
    landscape = reward_two_variable(a0, a1)
    assert np.unravel_index(landscape.argmax(), landscape.shape) == (100, 100)
    # agent 1's best response to any a0 is a1 = a0
    assert np.all(np.abs(grid[landscape.argmax(axis=1)] - grid) < 1e-12)


def test_two_variable_clips_out_of_range_actions():
    env = TwoVariable()
    env.reset()
    _, rewards, *_ = env.step({"agent_0": np.array([5.0]), "agent_1": np.array([-3.0])})
    assert rewards["agent_0"] == pytest.approx(reward_two_variable(1.0, 0.0))


def test_cook_purchaser_payoff_matrix():
    env = CookPurchaser()
    for cook in range(3):
        for buyer in range(3):
            env.reset()
            _, rewards, *_ = env.step({"agent_0": cook, "agent_1": np.int64(buyer)})
            assert rewards["agent_1"] == CookPurchaser.PAYOFF[cook, buyer]
    assert CookPurchaser.PAYOFF.max() == CookPurchaser.PAYOFF[1, 1] == CookPurchaser.optimum_reward


def test_obs_indices_gather_the_state():
    env = TwoVariable()
    obs, _ = env.reset()
    for agent in env.possible_agents:
        np.testing.assert_array_equal(obs[agent], env.state()[env.obs_indices(agent)])


@pytest.mark.parametrize(
    "actions, message",
    [
        ({"agent_0": np.array([0.5])}, "missing: ['agent_1']"),
        ({"agent_0": np.array([0.5]), "agent_1": np.array([0.5]), "agent_9": 1}, "unknown: ['agent_9']"),
        ({"agent_0": np.array([0.5, 0.5]), "agent_1": np.array([0.5])}, "must have shape (1,)"),
        ({"agent_0": np.array([np.nan]), "agent_1": np.array([0.5])}, "must be finite"),
        ({"agent_0": np.array([np.inf]), "agent_1": np.array([0.5])}, "must be finite"),
        ([0.5, 0.5], "must be a dict"),
    ],
)
def test_two_variable_bad_actions(actions, message):
    env = TwoVariable()
    env.reset()
    with pytest.raises(ValueError, match=None) as error:
        env.step(actions)
    assert message in str(error.value)


@pytest.mark.parametrize("bad", [3, -1, 1.5, "a", np.array([1, 2])])
def test_cook_purchaser_bad_discrete_action(bad):
    env = CookPurchaser()
    env.reset()
    with pytest.raises(ValueError, match=r"agent_0.*\[0, 3\)"):
        env.step({"agent_0": bad, "agent_1": 0})


def test_step_after_end_needs_reset():
    env = CookPurchaser()
    env.reset()
    env.step({"agent_0": 1, "agent_1": 1})
    with pytest.raises(ValueError, match="reset"):
        env.step({"agent_0": 1, "agent_1": 1})


def test_masked_lanes_pettingzoo_api_and_seeding():
    # parallel_api_test samples unmasked actions: it runs the game with blocked picks played as misses
    parallel_api_test(ml.make("toy/MaskedLanes-v0", illegal_action="miss"), num_cycles=20)
    parallel_seed_test(lambda: ml.make("toy/MaskedLanes-v0", illegal_action="miss"), num_cycles=20)


def test_masked_lanes_masks_follow_the_state_and_the_best_lanes_succeed():
    env = MaskedLanes()
    _, infos = env.reset(seed=0)
    seen, returns = set(), []
    for _ in range(20):
        total, done = 0.0, False
        while not done:
            state = env.state()
            blocked = [int(np.flatnonzero(infos[a]["action_mask"] == 0)[0]) for a in env.possible_agents]
            assert list(state[:3]).index(1.0) == blocked[0] and list(state[3:6]).index(1.0) == blocked[1]
            for agent in env.possible_agents:
                assert infos[agent]["action_mask"].dtype == np.int8
                np.testing.assert_array_equal(
                    env.action_mask_from_state(agent, state[None])[0], infos[agent]["action_mask"] == 1
                )
            seen.add(tuple(blocked))
            lanes = {a: MaskedLanes.best_lane(b) for a, b in zip(env.possible_agents, blocked)}
            _, rewards, terms, _, infos = env.step(lanes)
            assert rewards["agent_0"] == np.mean([MaskedLanes.LANE_PAYOFF[lane] for lane in lanes.values()])
            total, done = total + rewards["agent_0"], terms["agent_0"]
        assert env.is_terminal(env.state()[None])[0] and infos["agent_0"]["success"] is True
        returns.append(total)
        _, infos = env.reset()
    assert len(seen) == 9  # the masks change with the state
    assert abs(np.mean(returns) - MaskedLanes.optimum_return) < 0.2


def test_masked_lanes_rejects_a_masked_out_action_or_plays_it_as_a_miss():
    env = MaskedLanes()
    _, infos = env.reset(seed=1)
    blocked = int(np.flatnonzero(infos["agent_1"]["action_mask"] == 0)[0])
    allowed = np.flatnonzero(infos["agent_1"]["action_mask"]).tolist()
    with pytest.raises(
        ValueError,
        match=rf"action {blocked} of 'agent_1' is masked out; allowed actions: "
        rf"\[{allowed[0]}, {allowed[1]}\]",
    ):
        env.step({"agent_0": int(np.flatnonzero(infos["agent_0"]["action_mask"])[0]), "agent_1": blocked})
    miss = MaskedLanes(illegal_action="miss")
    _, infos = miss.reset(seed=1)
    lane_0 = MaskedLanes.best_lane(int(np.flatnonzero(infos["agent_0"]["action_mask"] == 0)[0]))
    _, rewards, *_ = miss.step({"agent_0": lane_0, "agent_1": blocked})
    assert rewards["agent_0"] == MaskedLanes.LANE_PAYOFF[lane_0] / 2
    _, _, _, _, infos = miss.step({"agent_0": 0, "agent_1": 0})
    assert infos["agent_0"]["success"] is False
    with pytest.raises(ValueError, match=r"illegal_action='skip' is not allowed"):
        MaskedLanes(illegal_action="skip")


def test_masked_lanes_snapshot_resumes_the_episode():
    env, copy = MaskedLanes(), MaskedLanes()
    _, infos = env.reset(seed=4)
    lanes = {a: int(np.flatnonzero(infos[a]["action_mask"])[0]) for a in env.possible_agents}
    infos = env.step(lanes)[4]
    copy.set_env_state(env.get_env_state())
    np.testing.assert_array_equal(copy.state(), env.state())
    lanes = {a: int(np.flatnonzero(infos[a]["action_mask"])[0]) for a in env.possible_agents}
    assert copy.step(lanes)[1] == env.step(lanes)[1]
    env.reset()
    copy.reset()
    np.testing.assert_array_equal(copy.state(), env.state())  # the RNG was restored too
