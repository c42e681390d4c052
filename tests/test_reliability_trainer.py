"""The Trainer under faults: NaN/inf from an env (raise or reset), manifested checkpoints, picklable errors."""

import csv
import pickle

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead import runs
from marl_lookahead.algos import NonFiniteError, Trainer, agent_models
from marl_lookahead.algos.policies import clone_models
from marl_lookahead.algos.returns import vtrace
from marl_lookahead.algos.rollout import RolloutCollector
from marl_lookahead.algos.update import UpdateConfig, update_in_place
from marl_lookahead.checkpoint import verify_checkpoint
from marl_lookahead.envs import VecConfig, register
from marl_lookahead.envs.vector import make_vec

pytestmark = pytest.mark.filterwarnings("ignore:.*has no get_env_state")


class Flaky(ParallelEnv):
    """Two agents, 6-step episodes, reward ``-(a0 - 0.5)^2 - (a1 - 0.5)^2``. The copy first reset with
    seed ``bad`` puts NaN into agent_0's obs at every ``every``-th step of its life."""

    metadata = {"name": "flaky_v0"}

    def __init__(self, every=None, bad=1):
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents = []
        self.state_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self._obs = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self._act = spaces.Box(-1, 1, (1,), np.float32)
        self.every, self.bad, self.copy, self.lifetime = every, bad, None, 0

    def observation_space(self, agent):
        return self._obs

    def action_space(self, agent):
        return self._act

    def state(self):
        return np.array([self.x, self.t], dtype=np.float32)

    def reset(self, seed=None, options=None):
        if self.copy is None:
            self.copy = seed
        self.x, self.t, self.agents = 0.0, 0, list(self.possible_agents)
        return {a: self.state() for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        self.lifetime += 1
        self.t += 1
        a0, a1 = float(actions["agent_0"][0]), float(actions["agent_1"][0])
        self.x = 0.5 * self.x + a0 - a1
        obs = {a: self.state() for a in self.agents}
        if self.every and self.copy == self.bad and self.lifetime % self.every == 0:
            obs["agent_0"][0] = np.nan
        reward = -((a0 - 0.5) ** 2) - (a1 - 0.5) ** 2
        done = self.t >= 6
        agents, self.agents = self.agents, [] if done else self.agents
        return (
            obs,
            {a: reward for a in agents},
            {a: False for a in agents},
            {a: done for a in agents},
            {a: {} for a in agents},
        )


register("test/Flaky-v0", Flaky, override=True)
ENV = "test/Flaky-v0"


def flaky_trainer(every, algo="mappo", **kwargs):
    models = agent_models(ENV, seed=0, n_steps=8, batch_size=8, n_epochs=2, policy_kwargs=dict(net_arch=[8]))
    return Trainer(
        ENV,
        models,
        algo,
        n_envs=2,
        seed=0,
        verbose=0,
        env_kwargs={"every": every},
        critic_kwargs=dict(net_arch=[8], batch_size=8, n_epochs=2),
        **kwargs,
    )


def parameters(trainer):
    out = {f"{a}.{k}": v.clone() for a, m in trainer.models.items() for k, v in m.policy.state_dict().items()}
    if trainer.critic is not None:
        out.update({f"critic.{k}": v.clone() for k, v in trainer.critic.state_dict().items()})
    return out


def test_nan_obs_with_raise_stops_with_a_checkpoint_naming_the_env_and_iteration(tmp_path):
    target = tmp_path / "nan"
    with flaky_trainer(11, nan_checkpoint=str(target)) as trainer:  # copy 1: NaN at its step 11
        assert trainer.vec.on_non_finite == "raise"
        trainer.learn(16)  # iteration 1: steps 1-8 of each copy
        good = parameters(trainer)
        with pytest.raises(
            NonFiniteError,
            match=r"in iteration 2 .*env 1 returned NaN/inf in its obs of "
            r"agent_0 after step",
        ) as error:
            trainer.learn(16)
    assert error.value.agent == "env 1" and error.value.iteration == 2
    assert error.value.checkpoint == str(target)
    verify_checkpoint(target)  # manifested like every checkpoint
    with Trainer.load(target, verbose=0) as restored:
        assert restored.num_timesteps == 16 and restored.iteration == 1
        restored_parameters = parameters(restored)
    assert good.keys() == restored_parameters.keys()
    assert all(th.equal(good[k], restored_parameters[k]) for k in good)


@pytest.mark.parametrize("algo", ["ippo", "happo"])
def test_nan_obs_with_reset_trains_on_counts_and_drops_the_steps(tmp_path, algo):
    with flaky_trainer(5, algo, vec={"on_non_finite": "reset"}, log_dir=str(tmp_path), log_formats=["csv"]) as trainer:
        trainer.learn(64)  # 4 iterations, copy 1 is reset at its steps 5, 10, ..., 30
        assert trainer.vec_env.non_finite_count == 6
        assert all(np.isfinite(p).all() for p in parameters(trainer).values())
        assert {length for _, length in trainer.episodes} == {6}  # the cut episodes are not reported
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(row["rollout/non_finite_resets"]) for row in rows] == [1, 2, 1, 2]


def test_collector_marks_reset_steps_invalid_and_update_ignores_them():
    with make_vec(ENV, 2, seed=0, on_non_finite="reset", every=5) as vec:
        models = agent_models(ENV, seed=0, n_steps=8, batch_size=8, n_epochs=2)
        batch, episodes, successes = RolloutCollector(vec, seed=0).collect(models, 8)
    expected = np.ones((8, 2), dtype=bool)
    expected[4, 1] = False  # copy 1's 5th step
    np.testing.assert_array_equal(batch.valid, expected)
    assert batch.truncated[4, 1] and episodes == [(episodes[0][0], 6)] and successes == []

    def updated(reward):
        batch.reward[4, 1] = reward
        policies, _ = update_in_place(clone_models(models), None, batch, UpdateConfig("ippo"), np.random.default_rng(0))
        return [p.detach().clone() for m in policies.values() for p in m.policy.parameters()]

    assert all(th.equal(a, b) for a, b in zip(updated(0.0), updated(1e6)))  # the step is not learned from

    batch.valid[...] = False
    with pytest.raises(ValueError, match="all 16 steps of the batch are marked invalid"):
        update_in_place(clone_models(models), None, batch, UpdateConfig("ippo"), np.random.default_rng(0))


def test_new_settings_are_saved_overridable_and_run_config_keys(tmp_path):
    with flaky_trainer(None, vec={"on_non_finite": "reset"}) as trainer:
        trainer.learn(16)
        path = trainer.save(tmp_path / "ckpt")
    with Trainer.load(path, verbose=0) as resumed:
        assert resumed.vec == VecConfig(on_non_finite="reset")
        assert resumed.vec_env.on_non_finite == "reset"
    overrides = {"backend": "async", "step_timeout": 30}  # fields of the saved transport
    with Trainer.load(path, verbose=0, vec=overrides) as resumed:
        assert resumed.vec == VecConfig("async", step_timeout=30, on_non_finite="reset")
        assert (resumed.vec_env.on_non_finite, resumed.vec_env.step_timeout) == ("reset", 30)
    with Trainer.load(path, verbose=0, vec_backend="async", step_timeout=30, on_non_finite="ignore") as resumed:
        assert (resumed.vec_env.on_non_finite, resumed.vec_env.step_timeout) == ("ignore", 30)  # older keys
    assert "vec" in runs.trainer_keys()


def test_non_finite_error_survives_pickling():
    error = NonFiniteError("agent_0: the actor loss is nan", "agent_0", 3, "/tmp/nan")
    copy = pickle.loads(pickle.dumps(error))
    assert type(copy) is NonFiniteError and str(copy) == str(error)
    assert (copy.agent, copy.iteration, copy.checkpoint) == ("agent_0", 3, "/tmp/nan")


def test_vtrace_treats_an_invalid_step_as_a_truncation_at_its_start():
    rng = np.random.default_rng(0)
    r, v, nv, log_rho = (rng.normal(size=(5, 2)) for _ in range(4))
    no = np.zeros((5, 2), dtype=bool)
    valid = np.ones((5, 2), dtype=bool)
    valid[2, 0] = False
    truncated = no.copy()
    truncated[2, 0] = True
    targets, adv = vtrace(r, v, nv, no, truncated, log_rho, 0.9, 0.8, valid=valid)
    assert adv[2, 0] == 0 and targets[2, 0] == v[2, 0]
    cut = r.copy(), nv.copy()  # the same as ending the episode at s_2 with a bootstrap from V(s_2)
    cut[0][2, 0], cut[1][2, 0] = v[2, 0] * (1 - 0.9), v[2, 0]
    expected = vtrace(cut[0], v, cut[1], no, truncated, log_rho, 0.9, 0.8)
    np.testing.assert_allclose(targets[:2], expected[0][:2])
    np.testing.assert_allclose(adv[:2], expected[1][:2])
