"""The "ray" vector-env backend: env copies in Ray actors (one session-scoped Ray, see conftest)."""

import csv

import numpy as np
import pytest

import marl_lookahead as ml
from marl_lookahead.envs.vector import EnvWorkerError


def masked_actions(vec, info, rng):
    """A random allowed action per agent and copy."""
    return {
        agent: np.array([rng.choice(np.flatnonzero(m)) for m in info["action_masks"][agent]])
        for agent in vec.possible_agents
    }


def test_ray_backend_equals_sync_across_auto_resets(ray_address):
    sync = ml.make_vec("toy/MaskedLanes-v0", 5, backend="sync", seed=3)
    ray_vec = ml.make_vec("toy/MaskedLanes-v0", 5, backend="ray", seed=3, envs_per_actor=2)
    assert len(ray_vec._vec.actors) == 3  # copies 0-1, 2-3 and 4
    assert ray_vec._vec.start_methods() == ["forkserver"] * 3  # env processes in actors never fork
    (obs_a, info_a), (obs_b, info_b) = sync.reset(), ray_vec.reset()
    rng, ends = np.random.default_rng(0), 0
    for _ in range(12):  # two-step episodes: every other step auto-resets every copy
        for agent in sync.possible_agents:
            np.testing.assert_array_equal(obs_a[agent], obs_b[agent])
            np.testing.assert_array_equal(info_a["action_masks"][agent], info_b["action_masks"][agent])
        actions = masked_actions(sync, info_a, rng)
        obs_a, rew_a, term_a, trunc_a, info_a = sync.step(actions)
        obs_b, rew_b, term_b, trunc_b, info_b = ray_vec.step(actions)
        for a, b in (
            (rew_a, rew_b),
            (term_a, term_b),
            (trunc_a, trunc_b),
            (info_a["state"], info_b["state"]),
            (info_a["final_state"], info_b["final_state"]),
            (info_a["episode_success"], info_b["episode_success"]),
        ):
            np.testing.assert_array_equal(a, b)
        assert not info_b["worker_restarted"].any()
        ends += int(info_a["done"].sum())
    assert ends == 30
    snapshots = ray_vec.get_env_states()
    assert repr(snapshots) == repr(sync.get_env_states())
    ray_vec.set_env_states(snapshots)
    sync.close()
    ray_vec.close()


def faulty_vec(tmp_path, fault: str, at_step: int, action: float = 0.5, **kwargs):
    """4 reset copies of ``test/FaultyTwoVariable-v0`` in 2 Ray actors (2 copies each), one of which faults
    (``fault``: "raise", "exit" or "hang") at its ``at_step``-th step, and the actions ``{agent: (4, 1)}``
    that play ``action`` in every copy; ``kwargs`` go to ``make_vec``."""
    vec = ml.make_vec(
        "test/FaultyTwoVariable-v0",
        4,
        backend="ray",
        envs_per_actor=2,
        seed=0,
        marker=str(tmp_path / "m"),
        fault=fault,
        at_step=at_step,
        **kwargs,
    )
    vec.reset()
    return vec, {a: np.full((4, 1), action, np.float32) for a in vec.possible_agents}


def test_env_exception_in_an_actor_names_the_copy(ray_address, tmp_path):
    vec, actions = faulty_vec(tmp_path, "raise", at_step=1)
    with pytest.raises(EnvWorkerError, match=r"env \d raised RuntimeError in step: injected fault"):
        vec.step(actions)


def test_dead_actor_with_raise_names_its_copies(ray_address, tmp_path):
    vec, actions = faulty_vec(tmp_path, "exit", at_step=2, on_worker_failure="raise")
    vec.step(actions)
    with pytest.raises(EnvWorkerError, match=r"env actor \d \(env copies \[\d, \d\]\) died during step") as error:
        vec.step(actions)
    assert error.value.indices in ([0, 1], [2, 3])


def test_hung_actor_is_killed_restarted_and_its_step_marked(ray_address, tmp_path):
    vec, actions = faulty_vec(tmp_path, "hang", at_step=2, action=1.0, step_timeout=3.0)
    vec.step(actions)
    _, rewards, terminated, truncated, info = vec.step(actions)
    lost = info["worker_restarted"]
    assert lost.sum() == 2 and (lost[:2].all() or lost[2:].all()) and vec.worker_restarts == 1
    assert (rewards[lost] == 0).all() and truncated[lost].all() and not terminated[lost].any()
    assert (rewards[~lost] == 4.0).all()  # the optimum of the two-variable game
    _, rewards, _, _, info = vec.step(actions)  # the restarted copies step again
    assert not info["worker_restarted"].any() and (rewards == 4.0).all()
    vec.close()


def test_actor_killed_mid_rollout_is_restarted_and_its_steps_masked(ray_address, tmp_path):
    env = "test/FaultyTwoVariable-v0"
    models = ml.agent_models(env, seed=0, n_steps=4, batch_size=16, n_epochs=1, policy_kwargs={"net_arch": [8]})
    invalid = []

    def record(local_vars, _globals):
        invalid.append(int((~local_vars["batch"].valid).sum()))
        return True

    with ml.Trainer(
        env,
        models,
        n_envs=4,
        vec={"backend": "ray", "envs_per_actor": 2},
        seed=0,
        log_dir=str(tmp_path),
        log_formats=("csv",),
        env_kwargs={"marker": str(tmp_path / "m"), "fault": "exit", "at_step": 6},
    ) as trainer:
        trainer.learn(48, callback=record)
        assert trainer.vec_env.worker_restarts == 1
    assert invalid == [0, 2, 0]  # step 6 of iteration 2 is lost for the two copies of the dead actor
    with open(tmp_path / "progress.csv", newline="") as handle:
        restarts = [float(row["rollout/worker_restarts"]) for row in csv.DictReader(handle)]
    assert restarts == [0, 1, 1]


def test_ray_options_need_the_ray_backend():
    with pytest.raises(ValueError, match="envs_per_actor=2 needs backend='ray', got backend='sync'"):
        ml.make_vec("toy/TwoVariable-v0", 2, backend="sync", envs_per_actor=2)
    with pytest.raises(ValueError, match="on_worker_failure must be one of"):
        ml.make_vec("toy/TwoVariable-v0", 2, backend="ray", on_worker_failure="ignore")
    with pytest.raises(ValueError, match="start_method for env processes inside Ray actors"):
        ml.make_vec("toy/TwoVariable-v0", 2, backend="ray", start_method="fork")
