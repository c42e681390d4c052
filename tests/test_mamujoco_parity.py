"""Parity with Gymnasium-Robotics ``mamujoco_v1``: same seeds and actions give equal observations,
states, rewards, terminations and truncations on every scenario both provide."""

import warnings

import numpy as np
import pytest

from marl_lookahead.envs.mamujoco import parallel_env

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from gymnasium_robotics import mamujoco_v1  # in the test extra: the suite fails without it

STEPS = 300

SHARED = [
    ("HalfCheetah", "2x3"),
    ("HalfCheetah", "6x1"),
    ("Ant", "2x4"),
    ("Ant", "2x4d"),
    ("Ant", "4x2"),
    ("Hopper", "3x1"),
    ("Walker2d", "2x3"),
    ("Humanoid", "9|8"),
    ("HumanoidStandup", "9|8"),
    ("Swimmer", "2x1"),
    ("Reacher", "2x1"),
    ("Pusher", "3p"),
    ("ManySegmentSwimmer", "4x2"),
    ("ManySegmentSwimmer", "10x2"),
    ("HalfCheetah", "2x3", {"max_episode_steps": 120}),  # truncation
    ("Ant", "4x2", {"healthy_z_range": (0.5, 1.0)}),  # terminations, and gym_kwargs reach the env
]
# Not compared here, because upstream is wrong: ManySegmentAnt (its nodes read the qpos/qvel of the wrong
# segment and its cross-segment neighbours are copies) and CoupledHalfCheetah (both cheetahs' nodes read
# the second cheetah's joints; it cannot be built on mujoco >= 3.6, sparse ten_J). Both are tested
# against the MuJoCo model itself in test_mamujoco_models.py.


def _pusher_orders(observation: np.ndarray) -> list[np.ndarray]:
    """mamujoco_v1 labels both Pusher shoulder joints 'r_wrist_roll_joint' and sorts them out of a set,
    so agent_0 sees (pan, lift) in either order from one construction to the next."""
    swapped = observation.copy()
    swapped[2:4], swapped[4:6] = observation[4:6], observation[2:4]
    return [observation, swapped]


@pytest.mark.parametrize("case", SHARED, ids=lambda case: "-".join(map(str, case)))
def test_same_trajectory_as_gymnasium_robotics(case):
    scenario, agent_conf, kwargs = (case + ({},))[:3]
    ours = parallel_env(scenario, agent_conf, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        theirs = mamujoco_v1.parallel_env(scenario, agent_conf, **kwargs)
    assert ours.possible_agents == theirs.possible_agents
    for agent in ours.possible_agents:
        assert ours.observation_space(agent).shape == theirs.observation_space(agent).shape
        assert ours.action_space(agent) == theirs.action_space(agent)

    rng = np.random.default_rng(7)
    episode, pusher_order, ended = 0, None, 0
    obs_ours, _ = ours.reset(seed=episode)
    obs_theirs, _ = theirs.reset(seed=episode)
    for _ in range(STEPS):
        for agent in ours.possible_agents:
            expected = obs_theirs[agent]
            if scenario == "Pusher" and agent == "agent_0":
                candidates = _pusher_orders(expected)
                if pusher_order is None:
                    pusher_order = next(i for i, c in enumerate(candidates) if np.array_equal(c, obs_ours[agent]))
                expected = candidates[pusher_order]
            np.testing.assert_array_equal(obs_ours[agent], expected)
        np.testing.assert_array_equal(ours.state()[: ours.base_state_size], theirs.state())
        actions = {
            agent: rng.uniform(space.low, space.high).astype(np.float32)
            for agent, space in ((a, ours.action_space(a)) for a in ours.possible_agents)
        }
        obs_ours, rewards, terminated, truncated, _ = ours.step(actions)
        obs_theirs, their_rewards, their_terminated, their_truncated, _ = theirs.step(actions)
        assert rewards == their_rewards
        assert terminated == their_terminated
        assert truncated == their_truncated
        if not ours.agents:
            ended += 1
            episode += 1
            obs_ours, _ = ours.reset(seed=episode)
            obs_theirs, _ = theirs.reset(seed=episode)
    if kwargs:
        assert ended > 0, "the case is meant to end episodes"
