import numpy as np
import pytest

import marl_lookahead as ml
from stubs import assert_copy_matches


def _random_actions(vec, rng):
    actions = {}
    for agent in vec.possible_agents:
        space = vec.action_space(agent)
        if hasattr(space, "n"):
            actions[agent] = rng.integers(0, space.n, size=vec.num_envs)
        else:
            actions[agent] = rng.uniform(space.low, space.high, size=(vec.num_envs, *space.shape)).astype(space.dtype)
    return actions


def _step_by_hand(env_id, n_envs, seed, actions_seq, **kwargs):
    """Reference: n single envs stepped in a Python loop with the same semantics as make_vec."""
    envs = [ml.make(env_id, **kwargs) for _ in range(n_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    records = []
    for actions in actions_seq:
        step = []
        for i, env in enumerate(envs):
            o, r, te, tr, _ = env.step({a: actions[a][i] for a in env.possible_agents})
            agent = env.possible_agents[0]
            final_obs, final_state = o, env.state()
            done = te[agent] or tr[agent]
            if done:
                o, _ = env.reset()
            step.append((o, env.state(), r[agent], te[agent], tr[agent], final_obs, final_state))
        records.append(step)
    return records


@pytest.mark.parametrize("backend", ["sync", "async"])
@pytest.mark.parametrize(
    "env_id, kwargs",
    [("toy/TwoVariable-v0", {}), ("mamujoco/Hopper-3x1-v0", {"max_episode_steps": 7})],
)
def test_vector_env_matches_single_envs(backend, env_id, kwargs):
    n_envs, seed, steps = 3, 11, 20
    rng = np.random.default_rng(0)
    with ml.make_vec(env_id, n_envs, backend=backend, seed=seed, **kwargs) as vec:
        obs, info = vec.reset()
        assert info["state"].shape == (n_envs, *vec.state_space.shape)
        actions_seq = [_random_actions(vec, rng) for _ in range(steps)]
        expected = _step_by_hand(env_id, n_envs, seed, actions_seq, **kwargs)
        ended = 0
        for actions, reference in zip(actions_seq, expected):
            step = vec.step(actions)
            obs, rewards, terminated, truncated, info = step
            assert rewards.shape == terminated.shape == truncated.shape == (n_envs,)
            np.testing.assert_array_equal(info["done"], terminated | truncated)
            for i, copy_reference in enumerate(reference):
                assert_copy_matches(step, i, vec.possible_agents, copy_reference)
                ended += copy_reference[3] or copy_reference[4]
        assert ended > 0  # the auto-reset path was exercised


def test_vector_env_is_deterministic_for_a_seed():
    def run(seed):
        with ml.make_vec("mamujoco/HalfCheetah-2x3-v0", 2, seed=seed) as vec:
            obs, _ = vec.reset()
            return obs["agent_0"].copy()

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def test_truncated_episode_reports_its_final_state():
    with ml.make_vec("mamujoco/HalfCheetah-2x3-v0", 2, seed=0, max_episode_steps=3) as vec:
        vec.reset()
        zeros = {a: np.zeros((2, *vec.action_space(a).shape), np.float32) for a in vec.possible_agents}
        for _ in range(2):
            _, _, _, truncated, _ = vec.step(zeros)
            assert not truncated.any()
        _, _, terminated, truncated, info = vec.step(zeros)
        assert truncated.all() and not terminated.any()
        assert not np.array_equal(info["final_state"], info["state"])


def test_default_backend_is_sync_without_a_native_vector_env():
    with ml.make_vec("toy/CookPurchaser-v0", 2) as vec:
        assert vec.backend == "sync"


@pytest.mark.parametrize("n_envs", [0, -2, 1.5, True])
def test_bad_n_envs(n_envs):
    with pytest.raises(ValueError, match="n_envs=.* is not allowed; it must be a positive finite int"):
        ml.make_vec("toy/TwoVariable-v0", n_envs)


def test_bad_backend_and_id():
    allowed = r"backend must be None or one of \('sync', 'async', 'ray'\) for 'toy/TwoVariable-v0'"
    with pytest.raises(ValueError, match=allowed):
        ml.make_vec("toy/TwoVariable-v0", 2, backend="threads")
    with pytest.raises(ValueError, match="got 'native' \\(this env has no native vector env\\)"):
        ml.make_vec("toy/TwoVariable-v0", 2, backend="native")
    with pytest.raises(ValueError, match="Did you mean"):
        ml.make_vec("toy/TwoVariabl-v0", 2)


def test_bad_start_method():
    with pytest.raises(ValueError, match=r"start_method must be None or one of \(.*'spawn'.*\), got 'thread'"):
        ml.make_vec("toy/TwoVariable-v0", 2, backend="async", start_method="thread")
    with pytest.raises(ValueError, match="start_method='spawn' needs backend='async', got backend='sync'"):
        ml.make_vec("toy/TwoVariable-v0", 2, start_method="spawn")


def test_spawned_workers_match_sync():
    rng = np.random.default_rng(3)
    with (
        ml.make_vec("toy/TwoVariable-v0", 2, backend="async", seed=4, start_method="spawn") as spawned,
        ml.make_vec("toy/TwoVariable-v0", 2, seed=4) as local,
    ):
        assert spawned.start_method == "spawn" and local.start_method is None
        spawned.reset(), local.reset()
        for _ in range(6):
            actions = _random_actions(local, rng)
            for ours, theirs in zip(spawned.step(actions)[:4], local.step(actions)[:4]):
                if isinstance(ours, dict):
                    for agent in ours:
                        np.testing.assert_array_equal(ours[agent], theirs[agent])
                else:
                    np.testing.assert_array_equal(ours, theirs)


def test_workers_are_not_forked_once_jax_is_loaded(monkeypatch):
    import multiprocessing
    import sys
    import types

    if multiprocessing.get_context().get_start_method() != "fork":
        pytest.skip("this platform does not fork by default")
    with ml.make_vec("toy/TwoVariable-v0", 1, backend="async") as vec:
        assert vec.start_method == "fork"
    monkeypatch.setitem(sys.modules, "jax", types.ModuleType("jax"))
    with ml.make_vec("toy/TwoVariable-v0", 1, backend="async") as vec:
        assert vec.start_method == "forkserver"
        vec.reset(seed=0)


def test_missing_agent_in_vector_step():
    with ml.make_vec("toy/CookPurchaser-v0", 2) as vec:
        vec.reset()
        with pytest.raises(ValueError, match=r"missing agents \['agent_1'\]"):
            vec.step({"agent_0": np.array([0, 1])})


def test_env_infos_are_batched():
    with ml.make_vec("mamujoco/HalfCheetah-2x3-v0", 2, seed=0) as vec:
        vec.reset()
        zeros = {a: np.zeros((2, *vec.action_space(a).shape), np.float32) for a in vec.possible_agents}
        *_, info = vec.step(zeros)
        assert info["team"]["x_velocity"].shape == (2,)  # MA-MuJoCo shares one info dict
    with ml.make_vec("toy/CookPurchaser-v0", 2, seed=0) as vec:
        vec.reset()
        *_, info = vec.step({"agent_0": np.array([0, 1]), "agent_1": np.array([0, 1])})
        assert "final_info" in info


@pytest.mark.parametrize("backend", ["sync", "async"])
def test_env_state_snapshots_restore_every_copy(backend):
    rng = np.random.default_rng(1)
    kwargs = dict(backend=backend, max_episode_steps=9)
    with (
        ml.make_vec("mamujoco/Hopper-3x1-v0", 2, seed=0, **kwargs) as vec,
        ml.make_vec("mamujoco/Hopper-3x1-v0", 2, seed=50, **kwargs) as other,
    ):
        vec.reset()
        for _ in range(5):
            vec.step(_random_actions(vec, rng))
        other.reset()
        other.set_env_states(vec.get_env_states())
        for _ in range(12):  # crosses the time limit, so auto-reset noise comes from the restored RNG
            actions = _random_actions(vec, rng)
            first, second = vec.step(actions), other.step(actions)
            np.testing.assert_array_equal(first[1], second[1])
            np.testing.assert_array_equal(first[4]["state"], second[4]["state"])
        with pytest.raises(ValueError, match="one entry per env"):
            other.set_env_states(vec.get_env_states()[:1])


def test_env_without_snapshots_says_so():
    from marl_lookahead.envs.joint import JointEnv
    from marl_lookahead.envs.toy import TwoVariable

    class Plain(TwoVariable):
        get_env_state = None

    with pytest.raises(ValueError, match="get_env_state"):
        _ = JointEnv(Plain()).env_state
