"""Teammate lookahead (paper Algorithm 1; Algorithm 2 with HAPPO): the twin forecasts.

A lookahead iteration calls the update operator psi twice: ``pi~ = psi(pi^k, pi^k)`` on twin data, on a
throw-away copy of the actors with the real critic only read (:meth:`TwinForecast.lookahead_round`),
then ``pi^{k+1} = psi(mu, pi^k)`` on real data sampled by ``mu = pi~`` (``Trainer._iteration``). This
module holds the forecasts that make pi~ on a twin's data (:class:`LearnedTwinForecast`,
:class:`OracleTwinForecast`) and :func:`make_forecast`, which builds the forecast of a config (it
re-exports :class:`LookaheadConfig` of :mod:`~marl_lookahead.algos.lookahead_config`). The twin itself
is :mod:`~marl_lookahead.algos.twin`, the twin-free forecasts (``"last_step"``, ``"random_direction"``)
:mod:`~marl_lookahead.algos.twin_free`, the protocol and mu :mod:`~marl_lookahead.algos.forecast`, the
``lookahead/`` measurements :mod:`~marl_lookahead.algos.probes`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch as th
from stable_baselines3.common.utils import ConstantSchedule

from marl_lookahead.algos.forecast import (
    Clock,
    Forecast,
    ForecastSetting,
    LookaheadForecast,
    NoForecast,
    Proposal,
    PsiContext,
)
from marl_lookahead.algos.lookahead_config import LookaheadConfig
from marl_lookahead.algos.policies import Agent, clone_models
from marl_lookahead.algos.rollout import RolloutBatch
from marl_lookahead.algos.twin import LearnedTwin, Logs, OracleTwin, Twin
from marl_lookahead.algos.twin_free import LastStep, RandomDirection
from marl_lookahead.algos.update import UpdateStats, fit_critic, update_in_place
from marl_lookahead.algos.utils import timed

__all__ = ["LookaheadConfig", "LearnedTwinForecast", "OracleTwinForecast", "TwinForecast", "make_forecast"]

RANDOM_DIRECTION_SEED_OFFSET = 104_729  # forecast="random_direction" draws from seed + this


class TwinForecast(LookaheadForecast):
    """pi~ = psi(pi^k, pi^k) on a twin's data, on throw-away copies of pi^k with the real critic only
    read (``lookahead_epochs``, ``_learning_rate``, ``_clip_range``, ``_target_kl`` and the minibatch size
    set on the copies); with ``lookahead_ensemble=K`` K copies, each on its own twin batch, averaged in
    parameter space; with ``lookahead_critic="copy"`` each reads a critic copy first fitted on its batch.
    :class:`LearnedTwinForecast` and :class:`OracleTwinForecast` build the twin.

    :param config: the settings.
    :param twin: the twin (:class:`~marl_lookahead.algos.twin.Twin`).
    :param psi: what the psi passes on twin data read: the trainer's critic, its RNG and its on-policy
        :class:`UpdateConfig`.
    :param real_batch_size: real steps per iteration (``n_envs * n_steps``), the unit of
        ``lookahead_rollouts``.
    """

    def __init__(self, config: LookaheadConfig, twin: Twin, psi: PsiContext, real_batch_size: int) -> None:
        super().__init__(config)
        self.twin, self.psi, self.real_batch_size = twin, psi, real_batch_size

    def has_data(self) -> bool:
        return self.twin.has_data()

    def prepare(self, clock: Clock, proposal: Proposal) -> None:
        """Algorithm 1, line 4: refit the twin on the buffer, unless ``fit_every`` skips the iteration
        (never the first fit). Logs ``model_refit`` (1 or 0) and the fit's own values."""
        with clock.phase("model fit"), timed(proposal.times, "model_fit"):
            if clock.iteration % self.config.twin.fit_every and self.twin.is_fitted:
                proposal.logs["model_refit"] = 0.0
            else:
                proposal.logs.update({**self.twin.fit(), "model_refit": 1.0})

    def lookahead_round(
        self, start: Mapping[str, Agent], order: Sequence[str] | None, clock: Clock, proposal: Proposal
    ) -> tuple[dict[str, Agent], UpdateStats | None]:
        """One round of pi~ = psi(start, start) on twin data (the class); returns ``(pi~, the first
        member's stats)``, the members' rollout logs (the last member's) in ``proposal.logs``."""
        cfg, (critic, rng, config), times = self.config.experimental, self.psi, proposal.times
        members, stats = [], None
        for _ in range(cfg.lookahead_ensemble):
            with timed(times, "model_rollout"):
                batch, rollout_logs = self.twin.rollout(start, rng)
            proposal.logs.update(rollout_logs)
            with timed(times, "lookahead_update"):
                reader = critic
                if cfg.lookahead_critic == "copy":
                    reader = copy.deepcopy(critic)
                    if cfg.lookahead_critic_epochs is not None:
                        reader.config["n_epochs"] = cfg.lookahead_critic_epochs
                    proposal.logs["lookahead_critic_loss"] = fit_critic(start, reader, batch, config, rng)["loss"]
                clones = self._clones(start, batch.size)
                member, member_stats = update_in_place(
                    clones, reader, batch, config, rng, train_critic=False, order=order
                )
            members.append(member)
            stats = stats or member_stats
        return average_policies(members), stats

    def _clones(self, start: Mapping[str, Agent], model_batch_size: int) -> dict[str, Agent]:
        """Throw-away copies of ``start`` with the lookahead update's hyperparameters."""
        cfg = self.config.experimental
        clones = clone_models(start)
        for model in clones.values():
            if cfg.lookahead_epochs is not None:
                model.n_epochs = cfg.lookahead_epochs
            if cfg.lookahead_learning_rate is not None:
                model.lr_schedule = ConstantSchedule(cfg.lookahead_learning_rate)
            if cfg.lookahead_clip_range is not None:
                model.clip_range = ConstantSchedule(cfg.lookahead_clip_range)
            if cfg.lookahead_target_kl is not None:
                model.target_kl = cfg.lookahead_target_kl
            if cfg.lookahead_rollouts is not None:  # as many minibatches as the real update
                model.batch_size = math.ceil(model.batch_size * model_batch_size / self.real_batch_size)
        return clones

    def take_in(self, batch: RolloutBatch, pi_k1: Mapping[str, Agent]) -> Logs:
        """Algorithm 1, line 7: the twin takes in the real batch (the env's own numbers)."""
        return self.twin.add(batch.env_batch, pi_k1)

    def memory_state(self) -> dict[str, Any]:
        return self.twin.state_dict()

    def load_memory_state(self, state: dict[str, Any]) -> None:
        self.twin.load_state_dict(state)

    def write_memory(self, folder: Path) -> None:
        self.twin.write(folder)

    def read_memory(self, folder: Path) -> None:
        self.twin.read(folder)

    def close(self) -> None:
        self.twin.close()


class LearnedTwinForecast(TwinForecast):
    """``forecast="learned"``: the twin is a :class:`~marl_lookahead.algos.twin.LearnedTwin`, a dynamics
    ensemble fitted on a replay buffer of the real transitions (seeded by ``seed``)."""

    def __init__(self, config: LookaheadConfig, setting: ForecastSetting) -> None:
        n_rollouts = twin_rollouts(config, setting.real_batch_size)
        twin = LearnedTwin(
            setting.env_id, setting.env_kwargs, setting.base_seed, n_rollouts, config.twin, setting.normalizer
        )
        super().__init__(config, twin, setting.psi, setting.real_batch_size)


class OracleTwinForecast(TwinForecast):
    """``forecast="oracle"``: the twin is an :class:`~marl_lookahead.algos.twin.OracleTwin`, copies of the real
    env started from the real envs' current states (an upper bound on what a perfect model gives)."""

    def __init__(self, config: LookaheadConfig, setting: ForecastSetting) -> None:
        n_rollouts = twin_rollouts(config, setting.real_batch_size)
        twin = OracleTwin(
            setting.env_id, setting.env_kwargs, setting.base_seed, n_rollouts, config.twin.model_horizon, setting.real,
            setting.normalizer,
        )  # fmt: skip
        super().__init__(config, twin, setting.psi, setting.real_batch_size)


def twin_rollouts(config: LookaheadConfig, real_batch_size: int) -> int:
    """Model trajectories per twin batch: ``model_rollouts``, or ``ceil(lookahead_rollouts * real batch /
    model_horizon)``."""
    share, twin = config.experimental.lookahead_rollouts, config.twin
    if share is None:
        return twin.model_rollouts
    return math.ceil(share * real_batch_size / twin.model_horizon)


def _last_step(config: LookaheadConfig, setting: ForecastSetting) -> LastStep:
    return LastStep(config)


def _random_direction(config: LookaheadConfig, setting: ForecastSetting) -> RandomDirection:
    return RandomDirection(config, None if setting.seed is None else setting.seed + RANDOM_DIRECTION_SEED_OFFSET)


FORECAST_KINDS: dict[str, Callable[[LookaheadConfig, ForecastSetting], Forecast]] = {
    "learned": LearnedTwinForecast,
    "oracle": OracleTwinForecast,
    "last_step": _last_step,
    "random_direction": _random_direction,
}  # the Forecast class of each kind


def make_forecast(config: LookaheadConfig | None, setting: ForecastSetting) -> Forecast:
    """The trainer's forecast: :class:`~marl_lookahead.algos.forecast.NoForecast` without a lookahead
    (``config`` None or ``lookahead_steps=0``), else the kind's class from :data:`FORECAST_KINDS`."""
    if config is None or config.lookahead_steps == 0:
        return NoForecast()
    return FORECAST_KINDS[config.forecast](config, setting)


@th.no_grad()
def average_policies(members: Sequence[Mapping[str, Agent]]) -> dict[str, Agent]:
    """The parameter-space mean of K ``{agent: model}`` sets (every floating policy tensor, log_std
    included), written into the first set's models, which are returned (K = 1: unchanged)."""
    first = dict(members[0])
    if len(members) == 1:
        return first
    for agent, model in first.items():
        states = [member[agent].policy.state_dict() for member in members]
        mean = {
            key: th.stack([state[key] for state in states]).mean(0) if value.is_floating_point() else value
            for key, value in states[0].items()
        }
        model.policy.load_state_dict(mean)
    return first
