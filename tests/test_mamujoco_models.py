"""The generated models and the scenarios that are wrong upstream (ManySegmentAnt, CoupledHalfCheetah),
checked against ground truth read from the MuJoCo model by joint and body names."""

import concurrent.futures
import importlib.util
import os
import warnings

import mujoco
import numpy as np
import pytest

import marl_lookahead
from marl_lookahead.envs.mamujoco import parallel_env
from marl_lookahead.envs.mamujoco.coupled import coupled_xml
from marl_lookahead.envs.mamujoco.many_segment import ant_xml, ant_xml_path, swimmer_xml

MODEL_FIELDS = (
    "body_parentid",
    "body_pos",
    "body_quat",
    "body_mass",
    "body_inertia",
    "jnt_type",
    "jnt_bodyid",
    "jnt_axis",
    "jnt_range",
    "jnt_stiffness",
    "dof_damping",
    "dof_armature",
    "geom_type",
    "geom_size",
    "geom_pos",
    "geom_quat",
    "geom_friction",
    "geom_contype",
    "geom_conaffinity",
    "actuator_trnid",
    "actuator_gear",
    "actuator_ctrlrange",
    "tendon_range",
    "tendon_stiffness",
)


def _joint_value(env, field, joint):
    model, data = env.single_agent_env.model, env.single_agent_env.data
    address = model.jnt_qposadr if field == "qpos" else model.jnt_dofadr
    return getattr(data, field)[address[model.joint(joint).id]]


def _assert_same_model(ours: mujoco.MjModel, theirs: mujoco.MjModel):
    for field in MODEL_FIELDS:
        np.testing.assert_allclose(getattr(ours, field), getattr(theirs, field), err_msg=field)
    assert ours.opt.timestep == theirs.opt.timestep and ours.opt.integrator == theirs.opt.integrator


def _upstream(module: str):
    """A module of gymnasium-robotics' MA-MuJoCo (test extra, with jinja2 for its templates)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return importlib.import_module(f"gymnasium_robotics.envs.multiagent_mujoco.{module}")


def _many_segment_ant_truth(env, agent_index: int, segments_per_agent: int, n_segments: int) -> np.ndarray:
    """An agent's observation at k=1 from joint/body names: own joints (qpos, qvel, clipped cfrc_ext of
    the joint's body and its ancestors up to the segment torso), the hips of the adjacent segments of
    other agents (qpos), then the free root joint (qpos without x, y; qvel)."""
    model, data = env.single_agent_env.model, env.single_agent_env.data
    segments = range(agent_index * segments_per_agent, (agent_index + 1) * segments_per_agent)
    own = sorted(f"{part}{leg}_{s}" for s in segments for leg in (1, 2) for part in ("hip", "ankle"))
    values, seen = [], set()
    for joint in own:
        body = model.jnt_bodyid[model.joint(joint).id]
        bodies = [model.body_parentid[model.body_parentid[body]], model.body_parentid[body]]
        bodies += [body] if joint.startswith("ankle") else []
        values += [_joint_value(env, "qpos", joint), _joint_value(env, "qvel", joint)]
        for b in bodies:
            if b not in seen:
                seen.add(b)
                values += list(np.clip(data.cfrc_ext[b], -1, 1))
    neighbours = [s for s in (segments[0] - 1, segments[-1] + 1) if 0 <= s < n_segments]
    values += [_joint_value(env, "qpos", hip) for hip in sorted(f"hip{leg}_{s}" for s in neighbours for leg in (1, 2))]
    root = model.joint("root").id
    values += list(data.qpos[model.jnt_qposadr[root] + 2 : model.jnt_qposadr[root] + 7])
    values += list(data.qvel[model.jnt_dofadr[root] : model.jnt_dofadr[root] + 6])
    return np.array(values)


@pytest.mark.parametrize(("n_agents", "segments_per_agent"), [(2, 3), (3, 1)])
def test_many_segment_ant_observes_its_own_joints_and_true_neighbours(n_agents, segments_per_agent):
    env = parallel_env("ManySegmentAnt", f"{n_agents}x{segments_per_agent}")
    model = env.single_agent_env.model
    rng = np.random.default_rng(0)
    observations, _ = env.reset(seed=0)
    for _ in range(20):
        for i, agent in enumerate(env.possible_agents):
            truth = _many_segment_ant_truth(env, i, segments_per_agent, n_agents * segments_per_agent)
            np.testing.assert_array_equal(observations[agent], truth)
        actions = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.agents}
        observations, *_ = env.step(actions)
    for i, agent in enumerate(env.possible_agents):
        actuated = [model.joint(model.actuator_trnid[a, 0]).name for a in env.act_indices(agent)]
        segments = range(i * segments_per_agent, (i + 1) * segments_per_agent)
        assert actuated == [f"{part}{leg}_{s}" for s in segments for leg in (1, 2) for part in ("hip", "ankle")]


def _tendon_jacobian_truth(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """d(tendon length)/dq of the straight tendon t0-t1, from the two sites' Jacobians."""
    jacobians = []
    for site in ("t0", "t1"):
        jac = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jac, None, model.site(site).id)
        jacobians.append(jac)
    direction = data.site("t1").xpos - data.site("t0").xpos
    return direction / np.linalg.norm(direction) @ (jacobians[1] - jacobians[0])


def test_coupled_cheetahs_observe_their_own_joints():
    env = parallel_env("CoupledHalfCheetah", "1p1")
    model, data = env.single_agent_env.model, env.single_agent_env.data
    rng = np.random.default_rng(1)
    observations, _ = env.reset(seed=0)
    for _ in range(30):
        roots = [f"root{axis}{c}" for c in "01" for axis in "xyz"]
        globals_ = [_joint_value(env, "qpos", j) for j in roots if not j.startswith("rootx")]
        globals_ += [_joint_value(env, "qvel", j) for j in roots]
        jacobian = _tendon_jacobian_truth(model, data)
        for cheetah, agent in enumerate(env.possible_agents):
            expected, tendon = [], []
            legs = ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
            for joint in sorted(f"{name}{cheetah}" for name in legs):
                expected += [_joint_value(env, "qpos", joint), _joint_value(env, "qvel", joint)]
                if joint.startswith("bthigh"):
                    start = len(expected)
                    expected += [jacobian[model.joint(j).dofadr[0]] for j in ("rootx0", "rootz0", "rootx1", "rootz1")]
                    expected += [data.ten_length[0], data.ten_velocity[0]]
                    tendon = slice(start, start + 4)
            observation = observations[agent]
            assert observation.shape == (len(expected) + len(globals_),)
            np.testing.assert_allclose(observation[tendon], np.array(expected)[tendon], atol=1e-12)
            expected[tendon] = observation[tendon]
            np.testing.assert_array_equal(observation, np.array(expected + globals_))
        actions = {a: rng.uniform(-1, 1, 6).astype(np.float32) for a in env.agents}
        observations, rewards, *_ = env.step(actions)
    assert np.abs(jacobian).max() > 0  # the tendon Jacobian was exercised (the cheetahs drifted apart)


def test_coupled_model_matches_gymnasium_robotics_asset():
    spec = importlib.util.find_spec("gymnasium_robotics")
    assert spec is not None, "gymnasium-robotics (test extra) is not installed"
    path = os.path.join(
        spec.submodule_search_locations[0], "envs", "multiagent_mujoco", "assets", "coupled_half_cheetah.xml"
    )
    _assert_same_model(mujoco.MjModel.from_xml_string(coupled_xml()), mujoco.MjModel.from_xml_path(path))


@pytest.mark.parametrize("n_segments", [1, 2, 5])
def test_many_segment_ant_model_matches_gymnasium_robotics_template(tmp_path, n_segments):
    template = _upstream("many_segment_ant")
    template.gen_asset(n_segs=n_segments, asset_path=str(tmp_path / "ant.xml"))
    _assert_same_model(
        mujoco.MjModel.from_xml_string(ant_xml(n_segments)), mujoco.MjModel.from_xml_path(str(tmp_path / "ant.xml"))
    )


@pytest.mark.parametrize("n_segments", [2, 3, 12])
def test_many_segment_swimmer_model_matches_gymnasium_robotics_template(tmp_path, n_segments):
    template = _upstream("many_segment_swimmer")
    template.gen_asset(n_segs=n_segments, asset_path=str(tmp_path / "swimmer.xml"))
    _assert_same_model(
        mujoco.MjModel.from_xml_string(swimmer_xml(n_segments)),
        mujoco.MjModel.from_xml_path(str(tmp_path / "swimmer.xml")),
    )


def _write_model(n_segments: int) -> str:
    return ant_xml_path(n_segments)


def test_generated_models_go_to_a_cache_safely_across_processes(tmp_path, monkeypatch):
    monkeypatch.setenv("MARL_LOOKAHEAD_CACHE", str(tmp_path))
    with concurrent.futures.ProcessPoolExecutor(2) as pool:
        paths = list(pool.map(_write_model, [3] * 6))
    assert len(set(paths)) == 1 and paths[0].startswith(str(tmp_path))
    assert os.listdir(os.path.dirname(paths[0])) == [os.path.basename(paths[0])]  # no temporary leftovers
    assert mujoco.MjModel.from_xml_path(paths[0]).nu == 12
    package = os.path.dirname(marl_lookahead.__file__)
    monkeypatch.delenv("MARL_LOOKAHEAD_CACHE")
    assert not parallel_env("ManySegmentSwimmer", "2x2").single_agent_env.fullpath.startswith(package)
