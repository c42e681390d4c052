"""The training progress bar moves with every vector step and names the phase of long iterations."""

from stable_baselines3.common.callbacks import BaseCallback

from marl_lookahead.algos import Trainer, agent_models
from marl_lookahead.algos.progress import TrainingProgress
from marl_lookahead.algos.rollout import RolloutCollector
from marl_lookahead.envs import make_vec

ENV = "toy/TwoVariable-v0"


def test_collect_reports_every_vector_step():
    models = agent_models(ENV, seed=0, n_steps=6, batch_size=6)
    collector = RolloutCollector(make_vec(ENV, 3, backend="sync"), seed=0)
    calls = []
    batch, _, _ = collector.collect(models, 6, on_step=calls.append)
    assert calls == [3] * 6 and batch.size == 18


def test_bar_advances_inside_the_rollout():
    class BarAtRolloutEnd(BaseCallback):
        def __init__(self):
            super().__init__()
            self.seen = []

        def _on_rollout_end(self):  # after the rollout, before the iteration's end is reported
            self.seen.append(self.model._progress.bar.n)

        def _on_step(self):
            return True

    models = agent_models(ENV, seed=0, n_steps=8, batch_size=8, n_epochs=1)
    callback = BarAtRolloutEnd()
    with Trainer(ENV, models, "mappo", n_envs=2, seed=0, verbose=0, log_formats=()) as trainer:
        trainer.learn(48, callback=callback, progress_bar=True)
    assert callback.seen == [16, 32, 48]


def test_phase_is_shown_once_an_iteration_is_long():
    quick = TrainingProgress(100, phase_after_s=3600.0)
    with quick.phase("rollout"):
        quick.advance(8)
    quick.end_iteration(8, ep_rew_mean=1.5)
    assert quick.bar.n == 8 and quick.postfix == {"ep_rew_mean": "1.5"}
    quick.close()

    slow = TrainingProgress(100, phase_after_s=0.0)
    with slow.phase("rollout"):
        slow.advance(8)
        assert slow.postfix == {"phase": "rollout"}
    with slow.phase("update"):
        assert slow.postfix == {"phase": "update"}
    slow.end_iteration(7, ep_rew_mean=None)  # a dropped non-finite step does not count
    assert slow.bar.n == 7
    with slow.phase("rollout"):  # from then on every iteration shows its phase
        assert slow.postfix["phase"] == "rollout"
    slow.close()


def test_disabled_progress_does_nothing():
    off = TrainingProgress(100, enabled=False)
    with off.phase("rollout"):
        off.advance(8)
    off.end_iteration(8, 1.0)
    off.close()
    assert off.bar is None and off.postfix == {}
