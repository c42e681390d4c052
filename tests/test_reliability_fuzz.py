"""Fuzzing: the run-config loader raises only ConfigError, env steps only ValueError."""

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import marl_lookahead as ml
from marl_lookahead import runs

FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
ODD_KEYS = ["ppo.n_epochs", "ppo.policy_kwargs.net_arch", "ppo.bogus", "bogus", "", ".", "steps.x", "ppo..n"]
KEYS = st.sampled_from(runs.known_keys() + ODD_KEYS)
TOKENS = list("ab1.-_:,{}[]'\"!&*#|>%@`? \t\n") + ["null", "~", "1e3", "ppo", "steps"]
YAMLISH = st.lists(st.sampled_from(TOKENS), max_size=30).map("".join)
PLAIN = st.one_of(st.none(), st.booleans(), st.integers(-10, 10**6), st.floats(allow_nan=True), st.text(max_size=5))
VALUES = st.recursive(
    PLAIN,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=6,
)
ASSIGNMENTS = st.tuples(KEYS, YAMLISH | st.text(max_size=10)).map("=".join) | st.text(max_size=12)


@FUZZ
@given(text=YAMLISH | st.text(max_size=40))
def test_load_file_on_random_text(tmp_path, text):
    path = tmp_path / "run.yaml"
    path.write_text(text)
    try:
        runs.load_file(path)
    except runs.ConfigError:
        pass


@FUZZ
@given(config=st.dictionaries(KEYS | st.text(max_size=8), VALUES, max_size=4))
def test_load_file_on_random_mappings(tmp_path, config):
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(config))
    try:
        assert yaml.safe_dump(runs.load_file(path)) == yaml.safe_dump(runs.validate(config))  # NaN-safe
    except runs.ConfigError:
        pass


@FUZZ
@given(assignments=st.lists(ASSIGNMENTS, max_size=3))
def test_apply_set_on_random_assignments(assignments):
    config = {"env": "toy/TwoVariable-v0", "steps": 10}
    for assignment in assignments:
        before = dict(config)
        try:
            runs.apply_set(config, assignment)
        except runs.ConfigError:
            assert config == before  # a refused --set changes nothing
    runs.validate(config)


SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-1, 3),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.complex_numbers(),
    st.text(max_size=2),
)
DTYPES = st.sampled_from(
    [np.float32, np.float64, np.float16, np.int64, np.int8, np.uint64, np.bool_, np.complex64, "U2"]
)


def actions_for(agents, shapes, odd):
    """Action dicts with one entry per agent of a plausible shape, with any dtype and value (NaN, inf,
    huge, out of range, in range); ``odd``: dicts with agents missing or unknown, and non-dicts."""
    shape = st.sampled_from(shapes)
    plausible = st.one_of(
        hnp.arrays(np.int64, shape, elements=st.integers(-1, 3)),
        hnp.arrays(np.float32, shape, elements=st.floats(-2, 2, width=32)),
        hnp.arrays(DTYPES, shape),
    )
    other = st.one_of(
        hnp.arrays(DTYPES, hnp.array_shapes(min_dims=0, max_dims=3, max_side=3)),
        SCALARS,
        st.lists(SCALARS, max_size=3),
        st.lists(st.lists(SCALARS, max_size=2), max_size=3),
    )
    value = st.one_of(plausible.map(np.asarray), other.map(lambda v: v))  # .map: no flattening, 1:1
    full = st.fixed_dictionaries({a: value for a in agents})
    extra = st.builds(lambda d, v: {**d, "agent_9": v}, full, value)
    partial = st.dictionaries(st.sampled_from(agents), value, max_size=len(agents) - 1)
    return st.one_of(extra, partial, SCALARS) if odd else full


@pytest.mark.parametrize("odd", [False, True])
@pytest.mark.parametrize("env_id", ["toy/TwoVariable-v0", "toy/CookPurchaser-v0"])
def test_toy_env_step_on_random_actions(env_id, odd):
    env = ml.make(env_id)

    @FUZZ
    @given(actions=actions_for(env.possible_agents, [(), (1,), (2,)], odd))
    def step(actions):
        env.reset(seed=0)
        try:
            env.step(actions)
        except ValueError:
            pass

    step()


@pytest.mark.parametrize("odd", [False, True])
@pytest.mark.parametrize("backend", ["sync", "async"])
@pytest.mark.parametrize("env_id", ["toy/TwoVariable-v0", "toy/CookPurchaser-v0"])
def test_vector_env_step_on_random_actions(env_id, backend, odd):
    with ml.make_vec(env_id, 2, backend=backend, seed=0) as vec:
        vec.reset()

        @FUZZ
        @given(actions=actions_for(vec.possible_agents, [(2,), (2, 1)], odd))
        def step(actions):
            try:
                vec.step(actions)
            except ValueError:
                pass

        step()
