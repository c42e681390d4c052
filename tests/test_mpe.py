import sys

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import parallel_api_test, parallel_seed_test

import marl_lookahead as ml
from marl_lookahead import optional
from marl_lookahead.envs.mpe import mpe2_module

IDS = [
    "mpe/simple_spread-v3",
    "mpe/simple_spread-continuous-v3",
    "mpe/simple_spread-v4",
    "mpe/simple_spread-continuous-v4",
]

# Recorded from mpe2 1.1.1's simple_spread_v3.parallel_env(N=3, local_ratio=0.5, max_cycles=25), reset
# with seed 7 and stepped with default_rng(0) actions (integers(5) per agent, or uniform(0, 1, 5) float32):
# the team reward (sum over agents) of each of the 25 steps, rounded to 1e-9. The v3 task must stay
# exactly this in every mpe2 we support, whatever module mpe2 ships it in.
V3_TEAM_REWARDS = {
    False: [
        -3.056444559,
        -3.215442211,
        -3.272739812,
        -3.321397273,
        -3.469997992,
        -3.716086766,
        -4.102840889,
        -4.221167193,
        -4.435000567,
        -4.544572763,
        -4.719151185,
        -4.853946588,
        -5.027383697,
        -5.075920051,
        -5.155283643,
        -5.219569235,
        -5.231000668,
        -5.216755603,
        -5.342175707,
        -5.332370486,
        -5.200780714,
        -4.913025564,
        -4.709445894,
        -4.684979383,
        -4.594193242,
    ],
    True: [
        -3.056444559,
        -3.10567866,
        -3.183952485,
        -3.344801753,
        -3.525094689,
        -3.719346825,
        -3.93394243,
        -4.125665799,
        -4.082371799,
        -4.021406016,
        -4.085774705,
        -4.122806364,
        -4.095452451,
        -4.167919824,
        -4.163608527,
        -4.205652091,
        -4.377665356,
        -4.412769632,
        -4.392789325,
        -5.356455212,
        -4.402786894,
        -4.31791104,
        -4.253719932,
        -4.223273741,
        -4.323187479,
    ],
}
V3_FIRST_OBS_AGENT_0 = [
    0.0,
    0.0,
    0.250190943,
    0.794427574,
    -1.239660382,
    -0.151970759,
    0.343947917,
    -0.858557701,
    -0.644126058,
    -1.237576365,
    0.301180452,
    -1.344013214,
    -0.649858356,
    -0.047320712,
    0.0,
    0.0,
    0.0,
    0.0,
]
V3_LAST_OBS_AGENT_2 = {
    False: [
        -0.431464165,
        -0.520369232,
        0.172918245,
        0.555254579,
        -1.162387609,
        0.087202251,
        0.42122063,
        -0.619384706,
        -0.566853404,
        -0.99840337,
        -0.062069666,
        0.993124783,
        0.484895229,
        -1.87326777,
        0.0,
        0.0,
        0.0,
        0.0,
    ],
    True: [
        0.265922815,
        0.008032443,
        0.28597039,
        1.01298213,
        -1.275439739,
        -0.370525301,
        0.308168471,
        -1.077112198,
        -0.679905534,
        -1.456130862,
        -0.307339609,
        -0.397075891,
        1.022773981,
        -1.416221261,
        0.0,
        0.0,
        0.0,
        0.0,
    ],
}


def _actions(rng, agents, continuous):
    if continuous:
        return {a: rng.uniform(0.0, 1.0, 5).astype(np.float32) for a in agents}
    return {a: int(rng.integers(5)) for a in agents}


@pytest.mark.parametrize("env_id", IDS)
def test_pettingzoo_api(env_id):
    parallel_api_test(ml.make(env_id), num_cycles=30)
    parallel_seed_test(lambda: ml.make(env_id), num_cycles=30)


@pytest.mark.parametrize("version", [3, 4])
@pytest.mark.parametrize("continuous", [False, True])
def test_v3_task_numbers_in_the_installed_mpe2(version, continuous):
    """v4 (mpe2 1.2) did not change the task at its defaults: observations, rewards and the 25-step
    truncation of our ids and of mpe2's own module equal mpe2 1.1.1's simple_spread_v3."""
    ours = ml.make(f"mpe/simple_spread{'-continuous' if continuous else ''}-v{version}")
    direct = mpe2_module(version).parallel_env(N=3, local_ratio=0.5, max_cycles=25, continuous_actions=continuous)
    for env in (ours, direct):
        obs, _ = env.reset(seed=7)
        np.testing.assert_allclose(obs["agent_0"], V3_FIRST_OBS_AGENT_0, atol=1e-8)
        rng, team, ends = np.random.default_rng(0), [], []
        while env.agents:
            obs, rewards, terminations, truncations, _ = env.step(_actions(rng, env.possible_agents, continuous))
            team.append(sum(rewards.values()) / (3 if env is ours else 1))  # ours pays every agent the sum
            ends.append((any(terminations.values()), all(truncations.values())))
        np.testing.assert_allclose(team, V3_TEAM_REWARDS[continuous], atol=1e-8)
        np.testing.assert_allclose(obs["agent_2"], V3_LAST_OBS_AGENT_2[continuous], atol=1e-8)
        assert ends == [(False, False)] * 24 + [(False, True)]


@pytest.mark.parametrize("version", [3, 4])
@pytest.mark.parametrize("continuous", [False, True])
def test_matches_mpe2_and_sums_its_rewards(version, continuous):
    kwargs = dict(N=4, local_ratio=0.3, max_cycles=12, continuous_actions=continuous)
    ours = ml.make(f"mpe/simple_spread-v{version}", **kwargs)
    direct = mpe2_module(version).parallel_env(**kwargs)
    obs, infos = ours.reset(seed=3)
    obs_direct, _ = direct.reset(seed=3)
    rng = np.random.default_rng(0)
    steps = 0
    while ours.agents:
        for agent in ours.possible_agents:
            np.testing.assert_array_equal(obs[agent], obs_direct[agent])
        np.testing.assert_array_equal(ours.state(), direct.state())
        actions = _actions(rng, ours.possible_agents, continuous)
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


def _cover_the_landmark(env):
    """Put the single agent on the single landmark at rest (success on the next step)."""
    world = env.unwrapped.world if hasattr(env, "unwrapped") and hasattr(env.unwrapped, "world") else env._env.world
    agent, landmark = world.agents[0], world.landmarks[0]
    agent.state.p_pos = landmark.state.p_pos.copy()
    agent.state.p_vel = np.zeros_like(agent.state.p_vel)


@pytest.mark.parametrize(
    "max_cycles, v3_end, v4_end",
    [
        (1, (False, True), (True, False)),  # success on the last allowed cycle: v3 truncates, v4 terminates
        (3, (True, False), (True, False)),  # success before it: both terminate
    ],
)
def test_success_on_the_last_cycle_is_where_v3_and_v4_differ(max_cycles, v3_end, v4_end):
    kwargs = dict(N=1, max_cycles=max_cycles, terminate_on_success=True)
    direct = mpe2_module(4).parallel_env(**kwargs)
    direct.reset(seed=0)
    _cover_the_landmark(direct.unwrapped)
    _, _, terminations, truncations, _ = direct.step({"agent_0": 0})
    assert (terminations["agent_0"], truncations["agent_0"]) == v4_end  # mpe2's own v4 rule
    for version, expected in ((3, v3_end), (4, v4_end)):
        env = ml.make(f"mpe/simple_spread-v{version}", **kwargs)
        env.reset(seed=0)
        _cover_the_landmark(env)
        _, _, terminations, truncations, _ = env.step({"agent_0": 0})
        assert (terminations["agent_0"], truncations["agent_0"]) == expected, version
        assert env.agents == []


def test_mpe2_not_installed_says_so(monkeypatch):
    monkeypatch.setattr(optional, "installed_version", lambda package: None)
    with pytest.raises(
        optional.MissingPackageError,
        match=r"mpe/simple_spread-v3: needs mpe2, which is not installed; install it with "
        r"`pip install 'marl-lookahead\[mpe\]'`",
    ):
        ml.make("mpe/simple_spread-v3")


@pytest.mark.parametrize(
    "installed, env_id, message",
    [
        ("1.3.0", "mpe/simple_spread-v3", r"needs mpe2>=1.0,<1.3, but mpe2 1.3.0 is installed: outside the supported"),
        ("0.0.1", "mpe/simple_spread-v4", r"needs mpe2>=1.0,<1.3, but mpe2 0.0.1 is installed"),
        (
            "1.1.1",
            "mpe/simple_spread-continuous-v4",
            r"needs mpe2>=1.2,<1.3, but mpe2 1.1.1 is installed: simple_spread_v4 came with mpe2 1.2 \(with this "
            r"mpe2, use mpe/simple_spread-v3\); install a supported version with `pip install 'mpe2>=1.2,<1.3'`",
        ),
    ],
)
def test_unsupported_mpe2_is_not_called_missing(monkeypatch, installed, env_id, message):
    monkeypatch.setattr(optional, "installed_version", lambda package: installed)
    with pytest.raises(optional.IncompatiblePackageError, match=message) as raised:
        ml.make(env_id)
    assert "not installed" not in str(raised.value)


def test_mpe2_with_a_changed_api_names_version_and_range(monkeypatch):
    monkeypatch.setitem(sys.modules, "mpe2.simple_spread_v4", None)  # as if mpe2 had renamed it again
    monkeypatch.setitem(sys.modules, "mpe2.simple_spread_v3", None)
    version = optional.installed_version("mpe2")
    expected = (
        rf"needs mpe2>=1.0,<1.3, but mpe2 {version} is installed: "
        r"ModuleNotFoundError: import of mpe2.simple_spread_v4"
    )
    with pytest.raises(optional.IncompatiblePackageError, match=expected) as raised:
        ml.make("mpe/simple_spread-v3")
    assert "not installed" not in str(raised.value)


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


@pytest.mark.parametrize("version", [3, 4])
def test_spaces(version):
    discrete = ml.make(f"mpe/simple_spread-v{version}")
    continuous = ml.make(f"mpe/simple_spread-continuous-v{version}", N=2)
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
        ({"N": 0}, "N=0 is not allowed; it must be a positive finite int"),
        ({"max_cycles": 2.5}, "max_cycles=2.5 is not allowed; it must be a positive finite int"),
        ({"local_ratio": 1.5}, r"local_ratio must be a number in \[0, 1\], got 1.5"),
        ({"continuous_actions": "yes"}, "continuous_actions must be True or False"),
        ({"terminate_on_success": 1}, "terminate_on_success must be True or False, got 1"),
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
