"""The trainer's structure: its state declared once, the twins and the forecasts behind one protocol
each, the iteration naming Algorithm 1's steps, psi's per-agent sample record."""

import ast
import inspect
from pathlib import Path

import numpy as np
import pytest
import torch as th

import marl_lookahead
from marl_lookahead.algos import Trainer
from marl_lookahead.algos.forecast import Forecast, NoForecast
from marl_lookahead.algos.lookahead import LookaheadConfig
from marl_lookahead.algos.state import restore, snapshot, trainer_parts
from marl_lookahead.algos.twin import LearnedTwin, OracleTwin, Twin
from marl_lookahead.algos.twin_free import LastStep
from marl_lookahead.algos.update import AgentSamples
from stubs import assert_same_state, chain_trainer, state_of, toy_trainer


def test_the_state_is_one_list_of_parts_and_a_snapshot_restores_all_of_them():
    with chain_trainer("happo", diagnostic_every=1) as trainer:
        assert [part.name for part in trainer_parts(trainer)] == [
            "policies", "critic", "lookahead", "counters", "envs", "rng",
        ]  # fmt: skip
        trainer.learn(8)
        saved, before = snapshot(trainer_parts(trainer)), state_of(trainer)
        scale, diagnostics = dict(trainer.forecast.scale_state), trainer.probes.rng.bit_generator.state
        trainer.learn(16)
        restore(trainer_parts(trainer), saved)
        assert_same_state(state_of(trainer), before)
        assert trainer.forecast.scale_state == scale
        assert trainer.probes.rng.bit_generator.state == diagnostics


@pytest.mark.parametrize("model", ["learned", "oracle"])
def test_both_twins_implement_the_twin_protocol(model):
    kind = {"learned": LearnedTwin, "oracle": OracleTwin}[model]
    lookahead = LookaheadConfig.for_env("toy/TwoVariable-v0", model=model)
    with toy_trainer("toy/TwoVariable-v0", "happo", lookahead=lookahead) as trainer:
        assert isinstance(trainer.forecast.twin, kind) and isinstance(trainer.forecast.twin, Twin)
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


FORECAST_KINDS = (
    "Forecast", "NoForecast", "LookaheadForecast", "TwinForecast", "LearnedTwinForecast", "OracleTwinForecast",
    "LastStep", "RandomDirection",
)  # fmt: skip


def test_every_forecast_kind_implements_the_protocol_and_no_package_code_branches_on_the_kind():
    assert all(isinstance(forecast, Forecast) for forecast in (NoForecast(), LastStep(LookaheadConfig())))
    package = Path(marl_lookahead.__file__).parent
    for path in package.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance":
                named = {getattr(n, "id", getattr(n, "attr", None)) for n in ast.walk(node.args[1])}
                assert not named & set(FORECAST_KINDS), f"{path.name}:{node.lineno} branches on a forecast kind"
    for name in ("trainer.py", "state.py", "probes.py"):  # the callers know only the protocol
        source = (package / "algos" / name).read_text()
        assert not [kind for kind in FORECAST_KINDS[2:] if kind in source], name


def test_the_iteration_names_the_papers_steps_in_order():
    source = inspect.getsource(Trainer._iteration)
    steps = ["self.forecast.propose(", "self._collect(", "self.probes.before_update(", "self._psi(",
             "self.forecast.observe(", "self.probes.after_update("]  # fmt: skip
    positions = [source.index(step) for step in steps]
    assert positions == sorted(positions)


@pytest.mark.parametrize(
    "lookahead", [False, dict(forecast="last_step", warmup_steps=0), dict(model="oracle", warmup_steps=0)]
)
def test_a_forecast_is_called_once_per_iteration_with_the_real_batch_and_the_updated_policies(monkeypatch, lookahead):
    calls = []
    with toy_trainer("toy/TwoVariable-v0", "happo", lookahead=lookahead) as trainer:
        forecast = trainer.forecast
        propose, observe = forecast.propose, forecast.observe

        def proposed(pi_k, order, clock):
            calls.append(
                ("propose", clock.iteration, {a: m.policy.state_dict()["log_std"].clone() for a, m in pi_k.items()})
            )
            return propose(pi_k, order, clock)

        def observed(batch, pi_k1):
            calls.append(
                ("observe", batch.size, {a: m.policy.state_dict()["log_std"].clone() for a, m in pi_k1.items()})
            )
            return observe(batch, pi_k1)

        monkeypatch.setattr(forecast, "propose", proposed)
        monkeypatch.setattr(forecast, "observe", observed)
        trainer.learn(3 * trainer.n_envs)
    assert [c[0] for c in calls] == ["propose", "observe"] * 3
    assert [c[1] for c in calls[::2]] == [0, 1, 2]
    assert all(c[1] == trainer.n_envs * trainer.n_steps for c in calls[1::2])
    for (_, _, after), (_, _, before_next) in zip(calls[1::2], calls[2::2]):  # observe sees pi^{k+1} = the next pi^k
        assert all(th.equal(after[a], before_next[a]) for a in after)
    assert any(not th.equal(calls[0][2][a], calls[1][2][a]) for a in calls[0][2])  # observe comes after the update
