"""The native MA-MuJoCo vector env equals the sync backend bit for bit, for every registered id."""

import numpy as np
import pytest
import torch as th

import marl_lookahead as ml
from marl_lookahead.envs.mamujoco.vector import MaMuJoCoVecEnv

IDS = ml.list_envs("mamujoco")
SLOW = ("Humanoid", "ManySegmentAnt")  # fewer steps where a step costs the most


def assert_same(ours, theirs, where="step"):
    """Equal nested dicts / arrays / scalars, dtypes of arrays included."""
    if isinstance(theirs, dict):
        assert isinstance(ours, dict) and set(ours) == set(theirs), (where, sorted(ours), sorted(theirs))
        for key in theirs:
            assert_same(ours[key], theirs[key], f"{where}[{key!r}]")
    elif isinstance(theirs, (tuple, list)):
        assert isinstance(ours, (tuple, list)) and len(ours) == len(theirs), where
        for i, (a, b) in enumerate(zip(ours, theirs)):
            assert_same(a, b, f"{where}[{i}]")
    else:
        theirs, ours = np.asarray(theirs), np.asarray(ours)
        assert ours.dtype == theirs.dtype, (where, ours.dtype, theirs.dtype)
        # the memory layout too: a policy's matmul may round differently on a transposed input
        assert ours.flags.c_contiguous == theirs.flags.c_contiguous, (where, ours.strides, theirs.strides)
        np.testing.assert_array_equal(ours, theirs, err_msg=where)


def _actions(vec, rng, scale=1.3):
    """Random actions, some outside the bounds (the envs clip them)."""
    return {
        a: (
            scale
            * rng.uniform(vec.action_space(a).low, vec.action_space(a).high, (vec.num_envs, *vec.action_space(a).shape))
        ).astype(np.float32)
        for a in vec.possible_agents
    }


@pytest.mark.parametrize("env_id", IDS)
def test_native_equals_sync_over_steps_and_auto_resets(env_id):
    n, seed, horizon = 3, 7, 6
    steps = 14 if env_id.split("/")[1].startswith(SLOW) else 40
    kwargs = dict(seed=seed, max_episode_steps=horizon)
    rng = np.random.default_rng(0)
    with (
        ml.make_vec(env_id, n, backend="native", **kwargs) as native,
        ml.make_vec(env_id, n, backend="sync", **kwargs) as sync,
    ):
        assert isinstance(native, MaMuJoCoVecEnv)
        assert_same(native.reset(), sync.reset(), "reset")
        ends = 0
        for t in range(steps):
            actions = _actions(sync, rng)
            ours, theirs = native.step(actions), sync.step(actions)
            assert_same(ours, theirs, f"step {t}")
            ends += theirs[4]["done"].sum()
        assert ends >= n  # auto-resets were compared
        assert_same(native.get_env_states(), sync.get_env_states(), "snapshots")


def _trained_weights(backend):
    from marl_lookahead.algos import Trainer, agent_models

    env = "mamujoco/Hopper-3x1-v0"  # terminations and time limits both end episodes here
    models = agent_models(env, seed=3, n_steps=16, batch_size=32, n_epochs=2, policy_kwargs=dict(net_arch=[8]))
    with Trainer(
        env,
        models,
        "happo",
        n_envs=3,
        seed=3,
        verbose=0,
        vec=backend,
        env_kwargs={"max_episode_steps": 10},
        critic_kwargs={"net_arch": [8]},
    ) as trainer:
        assert trainer.vec_env.backend == (backend or "native")
        trainer.learn(3 * 48)
        weights = {f"{a}.{k}": v.clone() for a, m in trainer.models.items() for k, v in m.policy.state_dict().items()}
        weights.update({f"critic.{k}": v.clone() for k, v in trainer.critic.state_dict().items()})
        return weights, list(trainer.episodes)


def test_training_on_the_default_native_backend_is_bit_identical_to_sync():
    threads = th.get_num_threads()
    th.set_num_threads(1)  # MKL may split a matmul differently between runs when it has several threads
    try:
        native, sync = _trained_weights(None), _trained_weights("sync")
    finally:
        th.set_num_threads(threads)
    assert native[1] == sync[1] and len(sync[1]) > 3
    assert native[0].keys() == sync[0].keys()
    for key, value in sync[0].items():
        assert th.equal(native[0][key], value), key


def test_snapshots_move_between_native_sync_and_back():
    rng = np.random.default_rng(2)
    kwargs = dict(seed=0, max_episode_steps=9)
    with (
        ml.make_vec("mamujoco/Hopper-3x1-v0", 2, backend="native", **kwargs) as native,
        ml.make_vec("mamujoco/Hopper-3x1-v0", 2, backend="sync", seed=50, max_episode_steps=9) as sync,
        ml.make_vec("mamujoco/Hopper-3x1-v0", 2, backend="native", seed=90, max_episode_steps=9) as again,
    ):
        native.reset(), sync.reset(), again.reset()
        for _ in range(5):
            native.step(_actions(native, rng))
        sync.set_env_states(native.get_env_states())
        for _ in range(12):  # crosses the time limit: the auto-reset noise comes from the restored RNGs
            actions = _actions(native, rng)
            assert_same(native.step(actions), sync.step(actions))
        again.set_env_states(sync.get_env_states())
        for _ in range(6):
            actions = _actions(native, rng)
            assert_same(again.step(actions), native.step(actions))
        with pytest.raises(ValueError, match="one entry per env"):
            again.set_env_states(native.get_env_states()[:1])


def test_worker_threads_give_the_same_numbers():
    rng = np.random.default_rng(4)
    with (
        ml.make_vec(
            "mamujoco/Walker2d-2x3-v0", 5, backend="native", seed=1, n_threads=2, max_episode_steps=8
        ) as threaded,
        ml.make_vec("mamujoco/Walker2d-2x3-v0", 5, backend="native", seed=1, max_episode_steps=8) as plain,
    ):
        assert_same(threaded.reset(), plain.reset())
        for _ in range(20):
            actions = _actions(plain, rng)
            assert_same(threaded.step(actions), plain.step(actions))
    with pytest.raises(ValueError, match="n_threads=0 is not allowed; it must be a positive finite int"):
        MaMuJoCoVecEnv(2, "Hopper", "3x1", n_threads=0)


def test_bad_actions_are_refused_before_any_copy_steps():
    with ml.make_vec("mamujoco/HalfCheetah-2x3-v0", 2, seed=0) as vec:
        vec.reset()
        state = vec.get_env_states()
        good = {a: np.zeros((2, 3), np.float32) for a in vec.possible_agents}
        with pytest.raises(ValueError, match=r"actions\['agent_1'\] must have shape \(2, 3\)"):
            vec.step({**good, "agent_1": np.zeros((2, 2))})
        with pytest.raises(ValueError, match=r"env 1 got"):
            vec.step({**good, "agent_0": np.array([[0, 0, 0], [np.nan, 0, 0]])})
        with pytest.raises(ValueError, match=r"missing agents \['agent_1'\]"):
            vec.step({"agent_0": good["agent_0"]})
        assert_same(vec.get_env_states(), state)
        with pytest.raises(ValueError, match="before reset"):
            MaMuJoCoVecEnv(1, "Hopper", "3x1").step(good)


@pytest.mark.parametrize("on_non_finite", ["raise", "reset"])
def test_non_finite_rewards_raise_or_reset_the_copy(on_non_finite, monkeypatch):
    from marl_lookahead.envs.errors import NonFiniteEnvError

    with ml.make_vec("mamujoco/HalfCheetah-2x3-v0", 3, seed=0, on_non_finite=on_non_finite) as vec:
        vec.reset()
        after = vec.robot.after

        def poisoned(*args):
            reward, terminated, info = after(*args)
            reward[1] = np.nan
            return reward, terminated, info

        monkeypatch.setattr(vec.robot, "after", poisoned)
        zeros = {a: np.zeros((3, 3), np.float32) for a in vec.possible_agents}
        if on_non_finite == "raise":
            with pytest.raises(NonFiniteEnvError, match="env 1 returned NaN/inf in its reward"):
                vec.step(zeros)
            return
        vec.step(zeros)
        obs, reward, terminated, truncated, info = vec.step(zeros)
        assert reward[1] == 0.0 and truncated[1] and not terminated[1] and info["non_finite"].tolist() == [0, 1, 0]
        assert vec.non_finite_count == 2 and vec.get_env_states()[1]["t"] == 0  # copy 1 started over


def test_the_vector_env_reads_the_robots_public_agent_layout_that_the_single_env_uses():
    import ast
    import inspect

    from marl_lookahead.envs.mamujoco import vector
    from marl_lookahead.envs.mamujoco.agent_layout import AgentLayout

    for obs_mode in ("local", "global"):
        with MaMuJoCoVecEnv(2, "Walker2d", "2x3", obs_mode=obs_mode) as vec:
            single = vec.envs[0]
            assert isinstance(single.layout, AgentLayout) and vec.layout is single.layout
            assert (vec.layout.onehots is None) == (obs_mode == "local")
            obs, info = vec.reset(seed=0)
            for agent in vec.possible_agents:  # the single env observes through the same layout
                assert single.action_space(agent).shape == vec.layout.act_index[agent].shape
                if obs_mode == "local":
                    np.testing.assert_array_equal(single.obs_indices(agent), vec.layout.obs_index[agent])
                    np.testing.assert_array_equal(obs[agent], info["state"][:, vec.layout.obs_index[agent]])
    # no private field of another object (the single envs' included) is read: only self's own
    tree = ast.parse(inspect.getsource(vector))
    private = [
        ast.unparse(node)
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and node.attr.startswith("_")
        and not node.attr.startswith("__")
        and not (isinstance(node.value, ast.Name) and node.value.id == "self")
    ]
    assert private == []
