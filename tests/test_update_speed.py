"""The fast update path: batch-level advantage normalization, the lean Gaussian log-prob, shared row
orders, fused Adam by default, and the torch thread count chosen by the Trainer, the CLI and the workers."""

import copy
import csv
import subprocess
import sys

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from marl_lookahead.algos import UpdateConfig, update_in_place
from marl_lookahead.algos.policies import log_prob_and_entropy
from marl_lookahead.algos.update import AgentSamples, _train_actor
from marl_lookahead.algos.utils import EpochShuffles
from marl_lookahead.sweep import process_pool
from stubs import hetero_trainer
from test_update import N_ENVS, T, actor_params, flat, make_batch, make_critic, make_models


def samples_of(model, batch, agent, advantages):
    obs, actions, logp = flat(batch.agents[agent], model)
    ones = th.ones(len(advantages))
    return AgentSamples(obs, actions, logp, ones, ones, advantages)


def test_advantages_are_normalized_over_the_batch_not_per_minibatch():
    models = make_models(n_agents=1, n_epochs=2, batch_size=T * N_ENVS // 4, learning_rate=3e-2)  # 4 minibatches
    model = models["agent_0"]
    batch = make_batch(models)
    raw = th.as_tensor(np.random.default_rng(1).normal(3.0, 5.0, T * N_ENVS), dtype=th.float32)
    normalized = (raw - raw.mean()) / (raw.std() + 1e-8)
    plain = copy.deepcopy(model)
    plain.normalize_advantage = False
    for m in (model, plain):
        m._current_progress_remaining = 1.0
    _train_actor("agent_0", model, samples_of(model, batch, "agent_0", raw), EpochShuffles(np.random.default_rng(0)))
    _train_actor(
        "agent_0", plain, samples_of(plain, batch, "agent_0", normalized), EpochShuffles(np.random.default_rng(0))
    )
    # per-minibatch normalization (SB3's) would rescale each quarter by its own statistics and differ here
    for key, value in actor_params(model).items():
        assert th.equal(value, actor_params(plain)[key]), key


def test_lean_gaussian_log_prob_equals_sb3_distribution_with_gradients():
    model = make_models(n_agents=1)["agent_0"]
    obs, actions = th.randn(32, 3), th.randn(32, 2)
    logp, entropy = log_prob_and_entropy(model, obs, actions)
    grads = th.autograd.grad(logp.sum() + entropy, list(model.policy.parameters()), allow_unused=True)
    dist = model.policy.get_distribution(obs)
    expected_logp, expected_entropy = dist.log_prob(actions), dist.entropy().mean()
    expected = th.autograd.grad(
        expected_logp.sum() + expected_entropy, list(model.policy.parameters()), allow_unused=True
    )
    th.testing.assert_close(logp, expected_logp, rtol=1e-6, atol=1e-6)
    th.testing.assert_close(entropy, expected_entropy, rtol=1e-6, atol=1e-6)
    for ours, theirs in zip(grads, expected):
        assert (ours is None) == (theirs is None)
        if ours is not None:
            th.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-6)


def test_every_network_of_an_update_shares_each_epochs_row_order():
    shuffles = EpochShuffles(np.random.default_rng(0))
    first = shuffles.order(10, 0)
    assert th.equal(shuffles.order(10, 0), first) and sorted(first.tolist()) == list(range(10))
    assert not th.equal(shuffles.order(10, 1), first)
    # MAPPO with 2 agents and a critic, all 3 epochs: 3 permutations drawn in all, not one per network
    models = make_models(n_agents=2, n_epochs=3, batch_size=8)
    critic = make_critic()
    critic.config.update(n_epochs=3, batch_size=8)
    rng = np.random.default_rng(5)
    update_in_place(models, critic, make_batch(models), UpdateConfig("mappo"), rng)
    expected = np.random.default_rng(5)
    for _ in range(3):
        expected.permutation(T * N_ENVS)
    assert rng.bit_generator.state == expected.bit_generator.state


def test_default_models_use_fused_adam_and_keep_a_users_optimizer():
    fused = make_models(n_agents=1)["agent_0"].policy.optimizer
    assert fused.param_groups[0]["fused"] and fused.param_groups[0]["eps"] == 1e-5
    mine = make_models(n_agents=1, policy_kwargs=dict(net_arch=[16], optimizer_kwargs={"eps": 1e-7}))
    group = mine["agent_0"].policy.optimizer.param_groups[0]
    assert not group["fused"] and group["eps"] == 1e-7
    assert make_critic().optimizer.param_groups[0]["fused"]


class ThreadsSeen(BaseCallback):
    def __init__(self):
        super().__init__()
        self.seen = set()

    def _on_step(self):
        self.seen.add(th.get_num_threads())
        return True


@pytest.mark.parametrize("threads, during", [(1, 1), (None, 2)])
def test_trainer_sets_its_threads_while_it_works_and_restores_the_users(threads, during, tmp_path):
    before = th.get_num_threads()
    th.set_num_threads(2)
    try:
        with hetero_trainer("happo", threads=threads, log_dir=str(tmp_path), log_formats=["csv"]) as trainer:
            seen = ThreadsSeen()
            trainer.learn(32, callback=seen)
            assert seen.seen == {during} and th.get_num_threads() == 2
            trainer.evaluate(n_episodes=1)
            assert th.get_num_threads() == 2
        with open(tmp_path / "progress.csv") as f:
            assert {row["time/threads"] for row in csv.DictReader(f)} == {str(during)}
    finally:
        th.set_num_threads(before)


def test_a_saved_trainer_keeps_its_threads_and_load_can_change_them(tmp_path):
    with hetero_trainer("happo", threads=2) as trainer:
        trainer.save(tmp_path / "checkpoint")
    from marl_lookahead.algos import Trainer

    with Trainer.load(tmp_path / "checkpoint") as kept, Trainer.load(tmp_path / "checkpoint", threads=1) as changed:
        assert kept.threads == 2 and changed.threads == 1


def test_trainer_rejects_a_bad_thread_count():
    with pytest.raises(ValueError, match="threads=0"):
        hetero_trainer("happo", threads=0)


def test_worker_processes_use_one_thread_unless_told():
    with process_pool(1) as pool:
        assert pool.submit(th.get_num_threads).result() == 1
    with process_pool(1, threads=2) as pool:
        assert pool.submit(th.get_num_threads).result() == 2


def test_cli_train_sets_and_records_its_threads(tmp_path):
    args = ["train", "toy/TwoVariable-v0", "--algo", "happo", "--steps", "32", "--out", "runs/t", "--threads", "1"]
    tiny = ["--set", "ppo.n_steps=16", "--set", "ppo.batch_size=16", "--no-progress"]
    result = subprocess.run(
        [sys.executable, "-m", "marl_lookahead", *args, *tiny], cwd=tmp_path, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert "torch intra-op threads: 1 in this process" in result.stdout
    assert "threads: 1" in (tmp_path / "runs/t/seed-0/config.yaml").read_text()
    bad = subprocess.run([sys.executable, "-m", "marl_lookahead", *args[:-1], "0"], cwd=tmp_path, capture_output=True)
    assert bad.returncode == 2 and b"--threads must be a positive integer, got 0" in bad.stderr
