"""What one iteration did (:class:`IterationStats`) and how it is logged (:func:`make_logger`,
:func:`record_iteration`)."""

from __future__ import annotations

import importlib.util
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import HumanOutputFormat, Logger, make_output_format

from marl_lookahead.algos.rollout import RolloutBatch
from marl_lookahead.algos.update import UpdateStats

if TYPE_CHECKING:
    from marl_lookahead.algos.trainer import Trainer

LOG_FORMATS = ("stdout", "csv", "tensorboard", "json", "log")


@dataclass
class IterationStats:
    """What one iteration did: returned by :meth:`Trainer._iteration`, logged by :meth:`Trainer._record`.

    :param batch: the real rollout (sampled by mu) as the update saw it (normalized, the env's own as
        ``batch.raw``, with ``normalize_observations`` / ``normalize_reward``).
    :param update: the stats of the real update psi(mu, pi^k).
    :param lookahead: ``lookahead/`` values of the lookahead (twin fit and rollout, scale, buffer,
        kl_gain, ...), in the order they were measured.
    :param diagnostics: ``lookahead/`` values of the step diagnostics and the noise floor.
    :param actions: ``actions/`` values: how far pi^{k+1}'s Gaussian means (and pi~'s, as
        ``<agent>/lookahead_mean_...``) lie outside the action box on the real batch
        (:func:`~marl_lookahead.algos.action_bounds.bound_logs`).
    :param times: wall time of each phase, in seconds.
    """

    batch: RolloutBatch | None = None
    update: UpdateStats | None = None
    lookahead: dict[str, float] = field(default_factory=dict)
    diagnostics: dict[str, float] = field(default_factory=dict)
    actions: dict[str, float] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)

    @property
    def lookahead_logs(self) -> dict[str, float]:
        """``lookahead`` and ``diagnostics`` together (what is logged under ``lookahead/``)."""
        return {**self.lookahead, **self.diagnostics}


def make_logger(log_dir: str | None, log_formats: Sequence[str], verbose: int) -> Logger:
    """The SB3 logger of a trainer: ``log_formats`` from :data:`LOG_FORMATS` (stdout only when ``verbose > 0``),
    the file formats written into ``log_dir``."""
    formats = [f for f in log_formats if f != "stdout" or verbose > 0]
    unknown = [f for f in formats if f not in LOG_FORMATS]
    if unknown:
        raise ValueError(f"log_formats has unknown entries {unknown}; allowed: {LOG_FORMATS}")
    if log_dir is None and any(f != "stdout" for f in formats):
        raise ValueError(f"log_formats={list(log_formats)} write files; pass log_dir= as well")
    if "tensorboard" in formats and importlib.util.find_spec("tensorboard") is None:
        raise ImportError("log_formats 'tensorboard' needs the tensorboard package: pip install tensorboard")
    writers = [HumanOutputFormat(sys.stdout) if f == "stdout" else make_output_format(f, log_dir) for f in formats]
    return Logger(log_dir, writers)


def record_iteration(trainer: Trainer, iteration: IterationStats, start_steps: int, start_time: float) -> None:
    """Record one iteration's values in ``trainer.logger`` (``rollout/``, ``time/``, ``train/``, ``lookahead/``,
    ``actions/``); ``start_steps`` and ``start_time``: where the current ``learn`` call began."""
    batch, stats, log = iteration.batch, iteration.update, trainer.logger.record
    if trainer.episodes:
        log("rollout/ep_rew_mean", mean_return(trainer.episodes))
        log("rollout/ep_len_mean", float(np.mean([n for _, n in trainer.episodes])))
    if trainer.successes:
        log("rollout/success_rate", float(np.mean(trainer.successes)))
    for agent, part in batch.agents.items():  # the env receives Box actions clipped to the bounds
        space = trainer.models[agent].action_space
        if isinstance(space, spaces.Box):
            outside = (part.actions < space.low) | (part.actions > space.high)
            log(f"rollout/{agent}/clipped_action_fraction", float(outside.mean()))
    elapsed = max(time.perf_counter() - start_time, 1e-9)
    if trainer.vec.backend == "ray":  # env actors restarted so far (lost steps left out)
        log("rollout/worker_restarts", trainer.vec_env.worker_restarts)
    if trainer.normalizer is not None:  # normalized entries at the clip bound (export's fold not exact there)
        for key, value in trainer.normalizer.clip_logs(batch).items():
            log(f"rollout/{key}", value)
    if trainer.vec.on_non_finite == "reset":  # env copies reset in this rollout for NaN/inf numbers
        log("rollout/non_finite_resets", int((~batch.valid).sum()))
    log("time/fps", int((trainer.num_timesteps - start_steps) / elapsed))
    log("time/threads", th.get_num_threads(), exclude="tensorboard")
    log("time/iterations", trainer.iteration, exclude="tensorboard")
    log("time/time_elapsed", int(elapsed), exclude="tensorboard")
    log("time/total_timesteps", trainer.num_timesteps, exclude="tensorboard")
    for agent, values in stats.agents.items():
        for key, value in values.items():
            log(f"train/{agent}/{key}", value)
    if stats.critic:
        log("train/critic_loss", stats.critic["loss"])
        log("train/explained_variance", stats.critic["explained_variance"])
    if trainer.algo == "happo":
        log("train/order", " ".join(stats.order), exclude=("tensorboard", "csv"))
    for key, value in iteration.lookahead_logs.items():
        log(f"lookahead/{key}", value)
    for key, value in iteration.actions.items():
        log(f"actions/{key}", value)
    look = trainer.lookahead_config
    if look is not None and (look.lookahead_steps > 0 or look.probes.diagnostic_every > 0):
        for phase, seconds in iteration.times.items():
            log(f"lookahead/time_{phase}", seconds)


def mean_return(episodes: Iterable[tuple[float, int]]) -> float:
    """The mean return of ``(return, length)`` episode records."""
    return float(np.mean([r for r, _ in episodes]))
