"""MA-MuJoCo envs: PettingZoo API, exact gathers, termination rule, global mode, physics state, render."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from marl_lookahead.envs.mamujoco import REGISTERED_CONFS, SCENARIOS, MaMuJoCoEnv, parallel_env
from marl_lookahead.envs.mamujoco.quantities import QuantityReader


def random_actions(env: MaMuJoCoEnv, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        agent: rng.uniform(env.action_space(agent).low, env.action_space(agent).high).astype(np.float32)
        for agent in env.agents
    }


def rollout(env: MaMuJoCoEnv, steps: int, seed: int = 0):
    """Yield (observations, terminated, truncated) after reset and after each step, resetting as needed."""
    rng = np.random.default_rng(seed)
    observations, _ = env.reset(seed=seed)
    yield observations, False, False
    for _ in range(steps):
        if not env.agents:
            observations, _ = env.reset()
            yield observations, False, False
        observations, _, terminated, truncated, _ = env.step(random_actions(env, rng))
        agent = next(iter(terminated))
        yield observations, terminated[agent], truncated[agent]


VARIANTS = [
    (
        "Ant",
        "2x4",
        {"agent_obsk": 2, "local_categories": [["qpos", "qvel", "cvel", "cinert", "qfrc_actuator"], ["qvel"]]},
    ),
    ("Ant", "4x2", {"include_cfrc_ext_in_observation": False, "contact_force_range": (-2.0, 2.0)}),
    ("Hopper", "3x1", {"global_categories": ("qpos", "qvel", "qfrc_actuator")}),
    ("HalfCheetah", "6x1", {"agent_obsk": 0, "exclude_current_positions_from_observation": False}),
    ("Humanoid", "9|8", {"include_cinert_in_observation": False, "include_cvel_in_observation": False}),
    (
        "Walker2d",
        "2x3",
        {
            "agent_factorization": {
                "partition": [
                    ["thigh_joint", "thigh_left_joint"],
                    ["leg_joint", "foot_joint", "leg_left_joint", "foot_left_joint"],
                ]
            }
        },
    ),
]


@pytest.mark.parametrize(("scenario", "agent_conf"), REGISTERED_CONFS)
def test_pettingzoo_api_and_seeding(scenario, agent_conf):
    env = parallel_env(scenario, agent_conf, max_episode_steps=40)
    parallel_api_test(env, num_cycles=60)
    parallel_seed_test(lambda: parallel_env(scenario, agent_conf), num_cycles=10)


@pytest.mark.parametrize(("scenario", "agent_conf", "kwargs"), [(s, c, {}) for s, c in REGISTERED_CONFS] + VARIANTS)
def test_observations_are_exact_gathers_of_the_state(scenario, agent_conf, kwargs):
    env = parallel_env(scenario, agent_conf, **kwargs)
    reader = QuantityReader(env.state_quantities)
    for observations, _, _ in rollout(env, 25):
        state = env.state()
        # the named state entries really are those MuJoCo quantities (checks every layout and extra)
        np.testing.assert_array_equal(reader.read(env.single_agent_env.model, env.single_agent_env.data), state)
        assert state.shape == env.state_space.shape
        for agent, observation in observations.items():
            np.testing.assert_array_equal(observation, state[env.obs_indices(agent)])
            np.testing.assert_array_equal(env.observe(agent), observation)
            assert observation in env.observation_space(agent)


def test_state_is_the_single_agent_observation_for_the_paper_tasks():
    for scenario, agent_conf, extra in [
        ("HalfCheetah", "2x3", 0),
        ("Ant", "2x4", 0),
        ("Ant", "4x2", 0),
        ("Walker2d", "2x3", 9),
        ("Hopper", "3x1", 6),
    ]:
        env = parallel_env(scenario, agent_conf)
        env.reset(seed=1)
        single = env.single_agent_env
        assert env.base_state_size == single.observation_space.shape[0]
        assert env.state_space.shape[0] == env.base_state_size + extra
        np.testing.assert_array_equal(env.state()[: env.base_state_size], single._get_obs())


def test_walker_and_hopper_extras_are_the_raw_velocities():
    walker = parallel_env("Walker2d", "2x3")
    hopper = parallel_env("Hopper", "3x1")
    for env in (walker, hopper):
        env.reset(seed=0)
        qvel = env.get_physics_state()[1]
        qvel[:] = 25.0  # beyond the observation's clip at 10
        env.set_physics_state(env.get_physics_state()[0], qvel)
        state = env.state()
        np.testing.assert_array_equal(state[env.base_state_size :], qvel)
        assert np.all(state[env.base_state_size - qvel.size : env.base_state_size] == 10.0)
    # the Walker2d agents observe the raw velocities (as mamujoco_v1 does), Hopper's the clipped ones
    assert 25.0 in walker.observe("agent_0") and 25.0 not in hopper.observe("agent_0")


@pytest.mark.parametrize(
    ("scenario", "agent_conf", "kwargs"),
    [
        ("Hopper", "3x1", {}),
        ("Walker2d", "2x3", {}),
        ("Humanoid", "9|8", {}),
        ("Ant", "2x4", {"healthy_z_range": (0.5, 1.0)}),
        ("ManySegmentAnt", "2x1", {"healthy_z_range": (0.3, 0.9)}),
        ("Walker2d", "2x3", {"healthy_z_range": (1.0, 2.0), "healthy_angle_range": (-0.5, 0.5)}),
    ],
)
def test_is_terminal_agrees_with_the_env(scenario, agent_conf, kwargs):
    env = parallel_env(scenario, agent_conf, **kwargs)
    terminations = 0
    for _, terminated, _ in rollout(env, 400):
        assert env.is_terminal(env.state()[None]).tolist() == [terminated]
        terminations += terminated
    assert terminations > 0


def test_is_terminal_on_batches_and_non_terminating_envs():
    hopper = parallel_env("Hopper", "3x1")
    hopper.reset(seed=0)
    healthy = hopper.state()
    qpos, qvel = hopper.get_physics_state()
    qvel[4] = 150.0  # |qvel| > 100 leaves healthy_state_range, although the observation clips it to 10
    hopper.set_physics_state(qpos, qvel)
    assert hopper.is_terminal(np.stack([healthy, hopper.state()])).tolist() == [False, True]
    never = parallel_env("Hopper", "3x1", terminate_when_unhealthy=False)
    size = never.state_space.shape[0]
    assert not never.is_terminal(np.stack([healthy[:size], hopper.state()[:size]])).any()
    cheetah = parallel_env("HalfCheetah", "2x3")
    assert cheetah.is_terminal(np.random.default_rng(0).normal(size=(5, 17)) * 100).tolist() == [False] * 5
    with pytest.raises(ValueError, match=r"shape \(B, 17\)"):
        cheetah.is_terminal(np.zeros((3, 5)))


def test_global_mode_observes_state_and_one_hot_id():
    env = parallel_env("Ant", "4x2", obs_mode="global")
    observations, _ = env.reset(seed=0)
    size = env.state_space.shape[0]
    for i, agent in enumerate(env.possible_agents):
        assert env.observation_space(agent).shape == (size + 4,)
        np.testing.assert_array_equal(observations[agent][:size], env.state())
        np.testing.assert_array_equal(observations[agent][size:], np.eye(4)[i])
        assert env.obs_indices(agent) is None
    parallel_api_test(env, num_cycles=20)


def test_act_indices_route_each_agent_to_its_joints():
    env = parallel_env("Ant", "2x4")
    env.reset(seed=0)
    model = env.single_agent_env.model
    joints = {
        agent: [model.joint(model.actuator_trnid[a, 0]).name for a in env.act_indices(agent)]
        for agent in env.possible_agents
    }
    assert joints == {
        "agent_0": ["hip_1", "ankle_1", "hip_2", "ankle_2"],
        "agent_1": ["hip_3", "ankle_3", "hip_4", "ankle_4"],
    }
    actions = {
        "agent_0": np.array([0.1, 0.2, 0.3, 0.4], np.float32),
        "agent_1": np.array([-0.1, -0.2, -0.3, -0.4], np.float32),
    }
    env.step(actions)
    for agent, action in actions.items():
        np.testing.assert_array_equal(env.single_agent_env.data.ctrl[env.act_indices(agent)], action.astype(np.float64))


def test_out_of_range_actions_are_clipped_and_counted():
    clipped, reference = parallel_env("HalfCheetah", "2x3"), parallel_env("HalfCheetah", "2x3")
    clipped.reset(seed=0)
    reference.reset(seed=0)
    high = {agent: np.full(3, 5.0, np.float32) for agent in clipped.possible_agents}
    ones = {agent: np.ones(3, np.float32) for agent in clipped.possible_agents}
    first, reward, *_ = clipped.step(high)
    second, reference_reward, *_ = reference.step(ones)
    assert reward == reference_reward and clipped.clipped_steps == 1 and reference.clipped_steps == 0
    np.testing.assert_array_equal(first["agent_0"], second["agent_0"])


def test_truncation_after_max_episode_steps():
    env = parallel_env("HalfCheetah", "2x3", max_episode_steps=3)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    flags = [env.step(random_actions(env, rng))[3]["agent_0"] for _ in range(3)]
    assert flags == [False, False, True] and env.agents == []


def test_physics_state_round_trip():
    env = parallel_env("Ant", "2x4")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    actions = [random_actions(env, rng) for _ in range(5)]
    saved, saved_state = env.get_physics_state(), env.state()
    first = [env.step(a)[0] for a in actions]
    env.set_physics_state(*saved)
    np.testing.assert_array_equal(env.get_physics_state()[0], saved[0])
    np.testing.assert_array_equal(env.state()[:27], saved_state[:27])  # the qpos[2:] and qvel part
    again = [env.step(a)[0] for a in actions]
    for a, b in zip(first, again):
        for agent in a:
            np.testing.assert_allclose(a[agent], b[agent], rtol=1e-7, atol=1e-7)
    with pytest.raises(ValueError, match=r"shapes \(15,\) and \(14,\)"):
        env.set_physics_state(np.zeros(3), np.zeros(14))


def test_scenarios_list_every_conf():
    assert set(SCENARIOS) == {
        "HalfCheetah",
        "Ant",
        "Hopper",
        "Walker2d",
        "Humanoid",
        "HumanoidStandup",
        "Swimmer",
        "Reacher",
        "Pusher",
        "CoupledHalfCheetah",
        "ManySegmentSwimmer",
        "ManySegmentAnt",
    }
    assert {
        ("HalfCheetah", "3x2"),
        ("Ant", "8x1"),
        ("Walker2d", "6x1"),
        ("Humanoid", "17x1"),
        ("ManySegmentSwimmer", "10x2"),
        ("ManySegmentAnt", "4x2"),
    } <= set(REGISTERED_CONFS)


def test_rgb_array_render_headless():
    env = parallel_env("HalfCheetah", "2x3", render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    try:
        frame = env.render()
    except Exception as error:  # `make test` installs EGL (the Makefile's gl target)
        pytest.fail(
            f"no headless OpenGL backend works here (MUJOCO_GL=egl or osmesa; `make gl` installs EGL): {error!r}"
        )
    finally:
        env.close()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0


@pytest.mark.parametrize(
    "env_id",
    [
        "mamujoco/HalfCheetah-2x3-v0",
        "mamujoco/Ant-2x4-v0",
        "mamujoco/Hopper-3x1-v0",
        "mamujoco/Humanoid-9|8-v0",
        "mamujoco/Reacher-2x1-v0",
        "mamujoco/Pusher-3p-v0",
        "mamujoco/CoupledHalfCheetah-1p1-v0",
        "mamujoco/ManySegmentAnt-2x3-v0",
    ],
)
def test_env_state_snapshot_continues_bit_for_bit(env_id):
    import json

    import marl_lookahead as ml

    rng = np.random.default_rng(0)
    env = ml.make(env_id, max_episode_steps=60)
    env.reset(seed=3)

    def act(e):
        return {a: rng.uniform(-1, 1, e.action_space(a).shape).astype(np.float32) for a in e.possible_agents}

    for _ in range(25):
        if not env.agents:
            env.reset()
        env.step(act(env))
    snapshot = json.loads(json.dumps(env.get_env_state()))  # survives a JSON round trip
    actions = [act(env) for _ in range(40)]
    copy = ml.make(env_id, max_episode_steps=60)
    copy.reset(seed=99)
    copy.set_env_state(snapshot)
    for step_actions in actions:
        for e in (env, copy):
            if not e.agents:
                e.reset()
        first = env.step(step_actions)
        second = copy.step(step_actions)
        for a, b in zip(first[:4], second[:4]):
            assert a.keys() == b.keys()
            for agent in a:
                np.testing.assert_array_equal(a[agent], b[agent])
        np.testing.assert_array_equal(env.state(), copy.state())
