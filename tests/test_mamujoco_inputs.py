"""Bad constructor arguments and bad actions raise ValueError saying what is allowed."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from marl_lookahead.envs.mamujoco import parallel_env


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [
        (("HalfCheetahh", "2x3"), {}, r"unknown scenario 'HalfCheetahh'; valid scenarios: .*HalfCheetah, Ant"),
        (("HalfCheetah", "2x4"), {}, r"unknown agent_conf '2x4' for HalfCheetah; valid agent_confs: 2x3, 6x1, 3x2"),
        (("Ant", None), {}, r"valid agent_confs: 2x4, 2x4d, 4x2, 8x1"),
        (("ManySegmentAnt", "4x"), {}, r"must be 'NxK' .* e\.g\. '2x3'"),
        (("ManySegmentSwimmer", "0x2"), {}, r"'NxK' \(N agents with K segments each, N, K >= 1"),
        (
            ("Ant", "2x4"),
            {"local_categories": [["qpos", "cfrc"]]},
            r"unknown categories \['cfrc'\] in local_categories\[0\]; allowed categories: qpos, qvel, qfrc_actuator",
        ),
        (
            ("Ant", "2x4"),
            {"global_categories": ("qpos", "tendon")},
            r"unknown categories \['tendon'\] in global_categories",
        ),
        (("Reacher", "2x1"), {"local_categories": [["ten_J"]]}, r"allowed categories: .*cfrc_ext, fingertip_dist$"),
        (("Ant", "2x4"), {"local_categories": "qpos"}, r"local_categories must be a non-empty list .* got 'qpos'"),
        (
            ("Ant", "2x4"),
            {"local_categories": ["qpos", "qvel"]},
            r"local_categories\[0\] must be a list of category names such as \['qpos', 'qvel'\], got 'qpos'",
        ),
        (
            ("Ant", "2x4"),
            {"global_categories": "qpos"},
            r"global_categories must be a list of category names .* got 'qpos'",
        ),
        (("Ant", "2x4"), {"agent_obsk": -1}, r"agent_obsk must be an int >= 0"),
        (("Ant", "2x4"), {"agent_obsk": None}, r"agent_obsk must be an int >= 0"),
        (("Ant", "2x4"), {"obs_mode": "full"}, r"obs_mode must be one of \['local', 'global'\], got 'full'"),
        (("Ant", "2x4"), {"render_mode": "rgb"}, r"render_mode must be one of \[None, 'human', 'rgb_array'"),
        (
            ("Ant", "2x4"),
            {"max_episode_steps": 0},
            "max_episode_steps=0 is not allowed; it must be a positive finite int",
        ),
        (("Ant", "2x4"), {"healthy_z": (0, 1)}, r"invalid keyword arguments \['healthy_z'\] for Ant"),
        (
            ("Hopper", None),
            {"agent_factorization": {"partition": [["thigh_joint"], ["leg_joint"]]}},
            r"missing: \['foot_joint'\], repeated: \[\]; joints: \['thigh_joint', 'leg_joint', 'foot_joint'\]",
        ),
        (
            ("Hopper", None),
            {"agent_factorization": {"partition": [["thigh", "leg_joint", "foot_joint"]]}},
            r"unknown node labels \['thigh'\] .* valid labels: \['thigh_joint'",
        ),
        (("Hopper", None), {"agent_factorization": {"parts": []}}, r"must be a dict with key 'partition'"),
    ],
)
def test_bad_arguments_say_what_is_allowed(args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        parallel_env(*args, **kwargs)


@pytest.fixture(scope="module")
def cheetah():
    return parallel_env("HalfCheetah", "2x3")


def _good(env):
    return {agent: np.zeros(3, np.float32) for agent in env.possible_agents}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.pop("agent_1"), r"missing: \['agent_1'\]"),
        (lambda a: a.update(agent_7=np.zeros(3)), r"unknown: \['agent_7'\]"),
        (
            lambda a: a.update(agent_0=np.zeros(4, np.float32)),
            r"action for 'agent_0' must have shape \(3,\), got shape \(4,\)",
        ),
        (
            lambda a: a.update(agent_1=np.zeros((3, 1))),
            r"action for 'agent_1' must have shape \(3,\), got shape \(3, 1\)",
        ),
        (lambda a: a.update(agent_0=np.array([0.0, np.nan, 0.0], np.float32)), r"action for 'agent_0' must be finite"),
        (lambda a: a.update(agent_1=np.array([np.inf, 0.0, 0.0])), r"action for 'agent_1' must be finite"),
        (lambda a: a.update(agent_0=np.array(["a", "b", "c"])), r"action for 'agent_0' must be numeric"),
    ],
)
def test_bad_actions_name_the_agent_and_what_is_allowed(cheetah, change, message):
    cheetah.reset(seed=0)
    actions = _good(cheetah)
    change(actions)
    with pytest.raises(ValueError, match=message):
        cheetah.step(actions)
    cheetah.step(_good(cheetah))  # the env is still usable


def test_lists_and_integer_actions_are_accepted(cheetah):
    cheetah.reset(seed=0)
    cheetah.step({"agent_0": [0.5, 0.0, -0.5], "agent_1": np.array([1, 0, -1])})


def test_actions_must_be_a_dict(cheetah):
    cheetah.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must be a dict"):
        cheetah.step([np.zeros(3), np.zeros(3)])


def test_step_without_a_running_episode():
    env = parallel_env("Swimmer", "2x1", max_episode_steps=1)
    with pytest.raises(ValueError, match=r"call reset\(\) first"):
        env.step({agent: np.zeros(1) for agent in env.possible_agents})
    env.reset(seed=0)
    env.step({agent: np.zeros(1) for agent in env.possible_agents})
    with pytest.raises(ValueError, match=r"ended or never started.*call reset\(\) first"):
        env.step({agent: np.zeros(1) for agent in env.possible_agents})


def test_unknown_agent_in_queries(cheetah):
    with pytest.raises(ValueError, match=r"unknown agent 'agent_9'; agents: \['agent_0', 'agent_1'\]"):
        cheetah.obs_indices("agent_9")


_dtypes = st.sampled_from([np.float32, np.float64, np.int64, np.bool_, np.complex128, np.str_, object])
_arrays = _dtypes.flatmap(
    lambda dtype: hnp.arrays(
        dtype,
        hnp.array_shapes(min_dims=0, max_dims=2, max_side=4),
        elements=None if dtype is not object else st.floats(allow_nan=True),
    )
)
_values = st.one_of(_arrays, st.none(), st.floats(), st.lists(st.floats(), max_size=4), st.text(max_size=3))
_keys = st.sampled_from(["agent_0", "agent_1", "agent_2", 0, None])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(st.dictionaries(_keys, _values, max_size=3), _values))
def test_random_actions_only_ever_raise_value_error(cheetah, actions):
    if not cheetah.agents:
        cheetah.reset(seed=0)
    try:
        cheetah.step(actions)
    except ValueError:
        pass
