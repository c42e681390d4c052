"""SMAX envs (jaxmarl): the ParallelEnv wrapper and the native vector env.

The jitted functions are compiled once per map and options per process, so every test uses the same
few envs (module fixtures, one option set); jit compiling dominates the module's run time.
"""

import numpy as np
import pytest

pytest.importorskip("jaxmarl", reason="SMAX tests need jaxmarl + jax: run `make test-smax`")

from pettingzoo.test import parallel_api_test  # noqa: E402

import marl_lookahead as ml  # noqa: E402
from marl_lookahead.envs.errors import NonFiniteEnvError  # noqa: E402
from marl_lookahead.envs.smax import MAPS, SMAXEnv, SMAXVecEnv  # noqa: E402
from marl_lookahead.envs.vector import VecParallelEnv  # noqa: E402
from stubs import assert_copy_matches  # noqa: E402

MAX_STEPS = 16  # random play on 3m ends some episodes by a wipe-out, others at this time limit
N_ENVS = 3


@pytest.fixture(scope="module")
def env():
    return SMAXEnv("3m", max_steps=MAX_STEPS)


@pytest.fixture(scope="module")
def vec():
    with ml.make_vec("smax/3m-v0", N_ENVS, seed=11, max_steps=MAX_STEPS) as vec:
        yield vec


def _masked_sampler(space, env, agent):
    """``space.sample`` that draws among the actions ``env`` allows ``agent`` now."""

    def sample(mask=None):
        return space.np_random.choice(np.flatnonzero(env._view.masks[env.possible_agents.index(agent)]))

    return sample


def _random_actions(masks, rng):
    """One allowed action per agent (single env: masks {agent: (A,)}; vector: {agent: (n, A)})."""

    def pick(mask):
        return rng.choice(np.flatnonzero(mask))

    return {agent: pick(m) if m.ndim == 1 else np.array([pick(row) for row in m]) for agent, m in masks.items()}


def _focus_fire(infos):
    """Every ally attacks the first enemy it may shoot, else moves right (action 1) towards them, or
    stops when dead."""
    actions = {}
    for agent, info in infos.items():
        mask = info["action_mask"]
        targets = np.flatnonzero(mask[5:])
        actions[agent] = 5 + targets[0] if targets.size else (1 if mask[1] else 4)
    return actions


@pytest.mark.parametrize(
    "map_name",
    ["3m", "2s3z"] + [pytest.param(m, marks=pytest.mark.slow) for m in MAPS if m not in ("3m", "2s3z")],
)  # every registered map under `make test-smax` (slow ones: a jit compile each)
def test_parallel_api(map_name, env):
    par_env = env if map_name == "3m" else SMAXEnv(map_name, max_steps=MAX_STEPS)
    for agent in par_env.possible_agents:  # parallel_api_test samples blindly; masked actions raise here
        space = par_env.action_space(agent)
        space.sample = _masked_sampler(space, par_env, agent)
    try:
        parallel_api_test(par_env, num_cycles=3 * MAX_STEPS)
    finally:
        for agent in par_env.possible_agents:
            del par_env.action_space(agent).sample
    assert par_env.state_space.contains(par_env.state())


def test_spaces_and_infos(env):
    obs, infos = env.reset(seed=0)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2"]
    assert env.action_space("agent_0").n == 8 and env.observation_space("agent_0").shape == (75,)
    assert env.state_space.shape == (72,) and env.state().dtype == np.float32
    mask = infos["agent_0"]["action_mask"]
    assert mask.dtype == bool and mask.shape == (8,)
    np.testing.assert_array_equal(mask, [1, 1, 1, 1, 1, 0, 0, 0])  # the enemy starts out of range


def test_masks_never_all_zero_and_follow_the_state_rule(env):
    rng = np.random.default_rng(0)
    obs, infos = env.reset(seed=3)
    states, masks, dead_seen = [env.state()], [infos], 0
    for _ in range(80):
        obs, _, terminated, truncated, infos = env.step(
            _random_actions({a: i["action_mask"] for a, i in infos.items()}, rng)
        )
        states.append(env.state())
        masks.append(infos)
        for agent, info in infos.items():
            assert info["action_mask"].any() and info["action_mask"][4]  # stop is always allowed
            if not obs[agent].any():  # a dead ally: stop only
                dead_seen += 1
                np.testing.assert_array_equal(np.flatnonzero(info["action_mask"]), [4])
        if terminated["agent_0"] or truncated["agent_0"]:
            obs, infos = env.reset()
            states.append(env.state())
            masks.append(infos)
    assert dead_seen > 0
    states = np.stack(states)
    attacks = 0
    for agent in env.possible_agents:
        expected = np.stack([info[agent]["action_mask"] for info in masks])
        np.testing.assert_array_equal(env.action_mask_from_state(agent, states), expected)
        attacks += expected[:, 5:].sum()
    assert attacks > 0  # the attack part of the rule was exercised


def test_masked_out_action_raises(env):
    env.reset(seed=0)
    message = r"action 5 of 'agent_1' is not available.*allowed actions: \[0, 1, 2, 3, 4\]"
    with pytest.raises(ValueError, match=message):
        env.step({"agent_0": 4, "agent_1": 5, "agent_2": 4})


def test_seeding_is_deterministic(env):
    def run(seed):
        rng = np.random.default_rng(5)
        obs, infos = env.reset(seed=seed)
        trace = [obs["agent_0"]]
        for _ in range(2 * MAX_STEPS):  # crosses an episode end: the next reset() goes on from the seed
            obs, reward, terminated, truncated, infos = env.step(
                _random_actions({a: i["action_mask"] for a, i in infos.items()}, rng)
            )
            trace += [obs["agent_0"], np.array([reward["agent_0"]])]
            if terminated["agent_0"] or truncated["agent_0"]:
                obs, infos = env.reset()
                trace.append(obs["agent_0"])
        return np.concatenate(trace)

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_win_is_terminated_with_success_and_time_limit_truncates(env):
    outcomes = []
    for seed in range(4):
        obs, infos = env.reset(seed=seed)
        for step in range(1, MAX_STEPS + 1):  # noqa: B007 (read after the loop)
            obs, reward, terminated, truncated, infos = env.step(_focus_fire(infos))
            assert "success" not in infos["agent_0"] or terminated["agent_0"] or truncated["agent_0"]
            if terminated["agent_0"] or truncated["agent_0"]:
                break
        assert terminated["agent_0"] != truncated["agent_0"] and env.agents == []
        assert truncated["agent_0"] == (step == MAX_STEPS and not terminated["agent_0"])
        outcomes.append((terminated["agent_0"], infos["agent_0"]["success"], reward["agent_0"]))
    wins = [o for o in outcomes if o[1]]
    assert wins and all(terminated and reward >= 1.0 for terminated, _, reward in wins)  # the win bonus
    with pytest.raises(ValueError, match="call reset"):
        env.step(_focus_fire(infos))


def test_episode_end_mapping(env):
    """terminated = a team is wiped out (success = the allies are the survivors); truncated = the time
    limit with both teams alive."""
    rng = np.random.default_rng(1)
    ends = {"terminated": 0, "truncated": 0}
    for seed in range(6):
        obs, infos = env.reset(seed=seed)
        for step in range(1, MAX_STEPS + 1):  # noqa: B007 (read after the loop)
            obs, _, terminated, truncated, infos = env.step(
                _random_actions({a: i["action_mask"] for a, i in infos.items()}, rng)
            )
            if terminated["agent_0"] or truncated["agent_0"]:
                break
        health = env.state()[: 6 * 10].reshape(6, 10)[:, 0]
        allies_alive, enemies_alive = health[:3].any(), health[3:].any()
        if truncated["agent_0"]:
            assert step == MAX_STEPS and allies_alive and enemies_alive and not terminated["agent_0"]
        else:
            assert terminated["agent_0"] and not (allies_alive and enemies_alive)
        assert infos["agent_0"]["success"] == bool(allies_alive and not enemies_alive)
        ends["terminated" if terminated["agent_0"] else "truncated"] += 1
    assert ends["terminated"] and ends["truncated"]


def _single_reference(seed, actions_seq):
    """Single envs stepped in a loop with VecParallelEnv's auto-reset semantics."""
    envs = [SMAXEnv("3m", max_steps=MAX_STEPS) for _ in range(N_ENVS)]
    for i, single in enumerate(envs):
        single.reset(seed=seed + i)
    records = []
    for actions in actions_seq:
        step = []
        for i, single in enumerate(envs):
            joint = {a: actions[a][i] for a in single.possible_agents}
            obs, reward, terminated, truncated, infos = single.step(joint)
            final_obs, final_state = obs, single.state()
            done = terminated["agent_0"] or truncated["agent_0"]
            success = infos["agent_0"]["success"] if done else None
            if done:
                obs, infos = single.reset()
            step.append(
                (
                    obs,
                    single.state(),
                    reward["agent_0"],
                    terminated["agent_0"],
                    truncated["agent_0"],
                    final_obs,
                    final_state,
                    {a: i["action_mask"] for a, i in infos.items()},
                    success,
                )
            )
        records.append(step)
    return records


def test_native_vector_env_matches_single_envs(vec):
    assert isinstance(vec, SMAXVecEnv) and vec.backend == "native" and vec.num_envs == N_ENVS
    rng = np.random.default_rng(2)
    obs, info = vec.reset(seed=11)
    assert info["state"].shape == (N_ENVS, 72) and info["action_masks"]["agent_0"].shape == (N_ENVS, 8)
    actions_seq, records, masks = [], [], info["action_masks"]
    for _ in range(3 * MAX_STEPS):
        actions = _random_actions(masks, rng)
        actions_seq.append(actions)
        records.append(vec.step(actions))
        masks = records[-1][4]["action_masks"]
    expected = _single_reference(11, actions_seq)
    ended, terminations = 0, 0
    for step, reference in zip(records, expected):
        _, _, terminated, truncated, info = step
        np.testing.assert_array_equal(info["done"], terminated | truncated)
        for i, (*single, mask, success) in enumerate(reference):
            assert_copy_matches(step, i, vec.possible_agents, single)
            te, tr = single[3:5]
            for agent in vec.possible_agents:
                np.testing.assert_array_equal(info["action_masks"][agent][i], mask[agent])
            if success is None:
                assert np.isnan(info["episode_success"][i])
            else:
                assert info["episode_success"][i] == float(success)
            ended += te or tr
            terminations += te
    assert 0 < terminations < ended  # auto-resets after both wipe-outs and time limits


@pytest.mark.parametrize("backend", ["sync", "async"])
def test_python_level_backends_give_the_same_numbers(vec, backend):
    rng = np.random.default_rng(6)
    with ml.make_vec("smax/3m-v0", N_ENVS, backend=backend, seed=11, max_steps=MAX_STEPS) as sync:
        assert isinstance(sync, VecParallelEnv) and sync.has_action_masks and vec.has_action_masks
        # jax is loaded here, so async workers must not be forked from this process
        assert sync.start_method == (None if backend == "sync" else "forkserver")
        runs = [sync.reset(), vec.reset(seed=11)]
        ended = 0
        for _ in range(2 * MAX_STEPS):
            for key in ("state", "action_masks"):
                np.testing.assert_equal(runs[0][-1][key], runs[1][-1][key])
            actions = _random_actions(runs[1][-1]["action_masks"], rng)
            runs = [sync.step(actions), vec.step(actions)]
            for key in ("final_state", "episode_success"):
                np.testing.assert_equal(runs[0][4][key], runs[1][4][key])
            for part in range(4):
                np.testing.assert_equal(runs[0][part], runs[1][part])
            ended += runs[1][4]["done"].sum()
        assert ended > 0


def test_native_snapshots_restore_exactly_and_move_to_single_envs(vec):
    rng = np.random.default_rng(4)
    _, info = vec.reset(seed=30)
    for _ in range(5):
        *_, info = vec.step(_random_actions(info["action_masks"], rng))
    snapshots = vec.get_env_states()
    single = SMAXEnv("3m", max_steps=MAX_STEPS)
    single.set_env_state(snapshots[1])
    np.testing.assert_array_equal(single.state(), info["state"][1])
    actions_seq = [_random_actions(info["action_masks"], np.random.default_rng(9))]
    first = vec.step(actions_seq[0])
    obs, reward, *_ = single.step({a: actions_seq[0][a][1] for a in single.possible_agents})
    assert first[1][1] == reward["agent_0"]
    np.testing.assert_array_equal(first[0]["agent_2"][1], obs["agent_2"])
    vec.set_env_states(snapshots)
    again = vec.step(actions_seq[0])
    np.testing.assert_array_equal(first[4]["state"], again[4]["state"])
    np.testing.assert_array_equal(first[1], again[1])
    with pytest.raises(ValueError, match="one entry per env"):
        vec.set_env_states(snapshots[:1])
    with pytest.raises(ValueError, match="between episodes"):
        vec.set_env_states([{"needs_reset": True}] * N_ENVS)


class _NaNCore:
    """The real core, whose vector step puts NaN in copy 1's observation of agent_0."""

    def __init__(self, core):
        self._real = core

    def __getattr__(self, name):
        return getattr(self._real, name)

    def vstep(self, *args):
        keys, states, buffer = self._real.vstep(*args)
        return keys, states, buffer.at[1, 0].set(np.nan)  # the buffer starts with agent_0's obs


@pytest.mark.parametrize("mode", ["raise", "reset"])
def test_non_finite_numbers(vec, monkeypatch, mode):
    monkeypatch.setattr(vec, "_core", _NaNCore(vec._core))
    monkeypatch.setattr(vec, "on_non_finite", mode)
    _, info = vec.reset(seed=0)
    count = vec.non_finite_count
    stop = {a: np.full(N_ENVS, 4) for a in vec.possible_agents}
    if mode == "raise":
        with pytest.raises(NonFiniteEnvError, match="env 1 returned NaN/inf in its obs of agent_0"):
            vec.step(stop)
        return
    obs, rewards, terminated, truncated, info = vec.step(stop)
    np.testing.assert_array_equal(info["non_finite"], [False, True, False])
    assert vec.non_finite_count == count + 1 and truncated[1] and not terminated[1]
    assert np.isfinite(obs["agent_0"]).all() and np.isnan(info["episode_success"][1])
    assert info["state"][1].tolist() != info["final_state"][1].tolist()  # copy 1 began a new episode


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: SMAXEnv("4m"), r"map_name must be one of \('3m'"),
        (lambda: SMAXEnv("3m", speed=2), r"unknown SMAX option\(s\) \['speed'\]; allowed"),
        (lambda: SMAXEnv("3m", max_steps=MAX_STEPS).reset(seed=-1), r"seed must be an integer in \[0, 2\*\*32\)"),
        (lambda: SMAXEnv("3m", max_steps=MAX_STEPS).reset(seed=2**32), r"seed must be an integer"),
        (lambda: SMAXEnv("3m", max_steps=MAX_STEPS).reset(seed=1.5), r"seed must be an integer"),
        (lambda: SMAXEnv("3m", max_steps=MAX_STEPS).step({}), "before reset"),
        (lambda: SMAXEnv("3m", max_steps=MAX_STEPS).state(), "before reset"),
        (
            lambda: SMAXEnv("3m", max_steps=MAX_STEPS).action_mask_from_state("agent_9", np.zeros((1, 72))),
            "agent must be one of",
        ),
        (
            lambda: SMAXEnv("3m", max_steps=MAX_STEPS).action_mask_from_state("agent_0", np.zeros(72)),
            r"states must have shape \(B, 72\)",
        ),
        (lambda: ml.make_vec("smax/3m-v0", 2, step_timeout=1.0), "step_timeout=1.0 needs backend='async'"),
        (lambda: ml.make_vec("smax/3m-v0", 2, on_non_finite="skip"), "on_non_finite must be one of"),
        (lambda: ml.make_vec("smax/3m-v0", 2, seed=2**32 - 1), r"seed \+ n_envs must be at most 2\*\*32"),
        (lambda: SMAXVecEnv(0), "n_envs=0 is not allowed; it must be a positive finite int"),
        (lambda: SMAXVecEnv(2, max_steps=MAX_STEPS).step({}), "before reset"),
    ],
)
def test_bad_inputs(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_forked_process_fails_clearly_instead_of_deadlocking(monkeypatch):
    from marl_lookahead.envs.smax import core

    monkeypatch.setattr(core, "_built_in_pid", -1)  # as in a worker forked after jax started
    with pytest.raises(RuntimeError, match="or 'async' with start_method='forkserver' or 'spawn'"):
        SMAXEnv("3m", max_steps=MAX_STEPS)


def test_bad_vector_actions(vec):
    vec.reset(seed=0)
    stop = {a: np.full(N_ENVS, 4) for a in vec.possible_agents}
    with pytest.raises(ValueError, match=r"exactly the keys \['agent_0', 'agent_1', 'agent_2'\]"):
        vec.step({"agent_0": stop["agent_0"]})
    with pytest.raises(ValueError, match=r"actions\['agent_1'\] must have shape \(3,\)"):
        vec.step({**stop, "agent_1": np.zeros(2, int)})
    attack = {**stop, "agent_2": np.array([4, 4, 6])}
    with pytest.raises(
        ValueError,
        match=r"actions\['agent_2'\] in env 2 is 6, which is masked out; "
        r"allowed actions: \[0, 1, 2, 3, 4\]",
    ):
        vec.step(attack)


def test_every_map_is_registered():
    assert ml.list_envs("smax") == sorted(f"smax/{m}-v0" for m in MAPS)
