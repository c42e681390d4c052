"""The trainer's structure (issue 15): its state declared once, the twins behind one protocol, psi's
per-agent sample record."""

import numpy as np
import pytest
import torch as th

from marl_lookahead.algos.lookahead import LookaheadConfig
from marl_lookahead.algos.state import restore, snapshot, trainer_parts
from marl_lookahead.algos.twin import LearnedTwin, OracleTwin, Twin
from marl_lookahead.algos.update import AgentSamples
from stubs import assert_same_state, chain_trainer, state_of, toy_trainer


def test_the_state_is_one_list_of_parts_and_a_snapshot_restores_all_of_them():
    with chain_trainer("happo", diagnostic_every=1) as trainer:
        assert [part.name for part in trainer_parts(trainer)] == [
            "policies", "critic", "lookahead", "counters", "envs", "rng",
        ]  # fmt: skip
        trainer.learn(8)
        saved, before = snapshot(trainer_parts(trainer)), state_of(trainer)
        scale, diagnostics = dict(trainer.lookahead.scale_state), trainer.diagnostics.rng.bit_generator.state
        trainer.learn(16)
        restore(trainer_parts(trainer), saved)
        assert_same_state(state_of(trainer), before)
        assert trainer.lookahead.scale_state == scale
        assert trainer.diagnostics.rng.bit_generator.state == diagnostics


@pytest.mark.parametrize("model", ["learned", "oracle"])
def test_both_twins_implement_the_twin_protocol(model):
    kind = {"learned": LearnedTwin, "oracle": OracleTwin}[model]
    lookahead = LookaheadConfig.for_env("toy/TwoVariable-v0", model=model)
    with toy_trainer("toy/TwoVariable-v0", "happo", lookahead=lookahead) as trainer:
        assert isinstance(trainer.lookahead.twin, kind) and isinstance(trainer.lookahead.twin, Twin)
        trainer.learn(3 * trainer.n_envs)
        stats = trainer.last_iteration
        assert stats.lookahead["active"] == 1.0 and stats.batch.size == trainer.n_envs * trainer.n_steps
        assert set(stats.times) >= {"model_fit", "model_rollout", "lookahead_update", "real_rollout", "real_update"}
        assert trainer.lookahead_logs == {**stats.lookahead, **stats.diagnostics}


def test_agent_samples_minibatches_cover_every_row_once():
    n = 10
    rows = th.arange(n, dtype=th.float32)
    samples = AgentSamples(rows[:, None], rows, rows, rows, rows, rows, mask=None, value_targets=rows + 100)
    batches = list(samples.minibatches(4, th.as_tensor(np.random.default_rng(0).permutation(n))))
    assert [len(b) for b in batches] == [4, 4, 2]
    seen = th.cat([b.advantages for b in batches])
    assert sorted(seen.tolist()) == list(range(n))
    for b in batches:  # every column indexed by the same rows
        assert th.equal(b.obs[:, 0], b.advantages) and th.equal(b.value_targets, b.advantages + 100)
        assert b.mask is None and b.old_values is None
