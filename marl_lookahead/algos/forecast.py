"""The forecast of the lookahead: where the behaviour policies mu of a real rollout come from.

Algorithm 1 calls a :class:`Forecast` twice per iteration k:

    mu = forecast.propose(pi^k, order)        lines 4-5: pi~, then mu = pi^k + alpha (pi~ - pi^k)
    ... collect with mu, pi^{k+1} = psi(mu, pi^k) ...
    forecast.observe(batch, pi^{k+1})         line 7: learn from the real batch / remember the step

One class per kind implements it: :class:`NoForecast` (plain training, mu = pi^k), the learned and the
oracle twin (:mod:`~marl_lookahead.algos.lookahead`: pi~ = psi(pi^k, pi^k) on twin data) and the
twin-free controls (:mod:`~marl_lookahead.algos.twin_free`: pi~ from the last real step).
:class:`LookaheadForecast` holds what the lookahead kinds share: warm-up, the L rounds, the scale alpha
(fixed or :class:`~marl_lookahead.algos.lookahead_config.AutoScale`'s estimate) and the first agent.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch as th

from marl_lookahead.algos.critic import CentralCritic
from marl_lookahead.algos.diagnostics import action_distributions, best_scale, steps
from marl_lookahead.algos.lookahead_config import AutoScale, LookaheadConfig
from marl_lookahead.algos.normalization import Normalizer
from marl_lookahead.algos.policies import Agent, clone_models
from marl_lookahead.algos.rollout import RolloutBatch, RolloutCollector
from marl_lookahead.algos.update import UpdateConfig, UpdateStats
from marl_lookahead.algos.utils import CheckpointedPart, NothingToSave

Logs = dict[str, float]
SCALE_FILE = "lookahead_scale.json"


@contextmanager
def _no_phase(name: str) -> Iterator[None]:
    yield


class Clock(NamedTuple):
    """Where training is when a forecast proposes.

    :param num_timesteps: real env steps so far.
    :param iteration: the iteration's index (0-based).
    :param phase: the trainer's progress-bar phase (``phase("model fit")`` is a context manager naming
        what runs).
    """

    num_timesteps: int
    iteration: int
    phase: Callable[[str], AbstractContextManager] = _no_phase


class PsiContext(NamedTuple):
    """What pi~'s psi passes read of the trainer: its critic (read, or copied), its RNG (minibatches,
    HAPPO order) and its on-policy update settings."""

    critic: CentralCritic | None
    rng: np.random.Generator
    config: UpdateConfig


@dataclass(frozen=True)
class ForecastSetting:
    """What a forecast is built from besides its config.

    :param env_id: the trainer's env (the twin's template, or what the oracle copies).
    :param env_kwargs: its keyword arguments.
    :param seed: seeds the dynamics ensemble, the twin's sampling and the oracle copies (and, with
        ``forecast="random_direction"``, the directions).
    :param real_batch_size: real steps per iteration (``n_envs * n_steps``).
    :param real: the trainer's real collector (the oracle starts its copies in its envs' states).
    :param normalizer: the trainer's observation / reward normalization: the twin models raw
        transitions, and its rollouts are normalized with these statistics for the policies (None: none).
    :param psi: see :class:`PsiContext`.
    """

    env_id: str
    env_kwargs: dict[str, Any]
    seed: int | None
    real_batch_size: int
    real: RolloutCollector
    normalizer: Normalizer | None
    psi: PsiContext

    @property
    def base_seed(self) -> int:
        return 0 if self.seed is None else self.seed


@dataclass
class Proposal:
    """What :meth:`Forecast.propose` returns.

    :param behaviour: mu, ``{agent: model}``: the policies the real rollout is collected with.
    :param lookahead: pi~ before any scaling; None when mu = pi^k (plain training, warm-up), so that the
        real update is on-policy.
    :param update: the stats of pi~'s last psi pass on twin data (None: there was none).
    :param logs: ``lookahead/`` values, in the order they were measured.
    :param times: wall time of each phase, in seconds.
    """

    behaviour: dict[str, Agent]
    lookahead: dict[str, Agent] | None = None
    update: UpdateStats | None = None
    logs: Logs = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Forecast(CheckpointedPart, Protocol):
    """Proposes the behaviour policies of each real rollout and learns from the real data."""

    def shares_order(self, num_timesteps: int) -> bool:
        """Whether this iteration's two psi passes use one HAPPO order (drawn by the trainer before
        :meth:`propose`; the paper's Algorithm 2)."""

    def propose(self, pi_k: Mapping[str, Agent], order: Sequence[str] | None, clock: Clock) -> Proposal:
        """mu for the next real rollout from the current policies pi^k (never changed); ``order``: the
        shared HAPPO order or None."""

    def observe(self, batch: RolloutBatch, pi_k1: Mapping[str, Agent]) -> Logs:
        """Take in the real batch (as collected by the last proposal's mu) and pi^{k+1}, the policies
        after the real update; returns ``lookahead/`` values."""


class NoForecast(NothingToSave):
    """Plain IPPO / MAPPO / HAPPO: mu = pi^k in every iteration; nothing to learn or save."""

    def shares_order(self, num_timesteps: int) -> bool:
        return False

    def propose(self, pi_k: Mapping[str, Agent], order: Sequence[str] | None, clock: Clock) -> Proposal:
        return Proposal(dict(pi_k))

    def observe(self, batch: RolloutBatch, pi_k1: Mapping[str, Agent]) -> Logs:
        return {}

    def close(self) -> None:
        """Release the kind's envs (none by default)."""
        return None


class LookaheadForecast(ABC):
    """The part every lookahead forecast shares; a kind supplies :meth:`has_data` (whether it can make
    pi~), :meth:`lookahead_round` (one round pi~ from a start), :meth:`take_in` (the real batch) and its
    own state.

    Iterations before ``warmup_steps`` real steps (and before :meth:`has_data`) are plain. In a lookahead
    iteration pi~ is ``lookahead_steps`` rounds, each from the newest pi~ (paper C.2), and mu = pi^k +
    alpha (pi~ - pi^k) in parameter space (pi~ itself at alpha = 1); with ``first_agent="start"`` the
    shared order's first agent acts with a copy of pi^k. With :class:`AutoScale` alpha is the
    bias-corrected EMA of the measured alpha* = <Delta, Delta~> / |Delta~|^2 (Delta the real step, Delta~
    the lookahead step, in pi^k's local KL metric, :mod:`~marl_lookahead.algos.diagnostics`), each
    measurement clipped to [0, 1]; 1 until the first.

    :param config: the settings.
    """

    def __init__(self, config: LookaheadConfig) -> None:
        self.config = config
        self.scale_state = {"ema": 0.0, "count": 0}  # AutoScale: the EMA of the measured alpha*
        self._step: tuple[dict[str, Agent], dict[str, Agent]] | None = None  # AutoScale: (pi^k copy, pi~)

    # ------------------------------------------------------------------ what a kind supplies
    @abstractmethod
    def has_data(self) -> bool:
        """Whether pi~ can be made (the twin has data, or the last step exists)."""

    @abstractmethod
    def lookahead_round(
        self, start: Mapping[str, Agent], order: Sequence[str] | None, clock: Clock, proposal: Proposal
    ) -> tuple[dict[str, Agent], UpdateStats | None]:
        """pi~ from ``start`` (copies; ``start`` is not changed) and its psi stats (None: no psi pass); its
        logs and times go into ``proposal``."""

    @abstractmethod
    def take_in(self, batch: RolloutBatch, pi_k1: Mapping[str, Agent]) -> Logs:
        """Learn from the real batch / remember pi^{k+1}; returns ``lookahead/`` values."""

    def prepare(self, clock: Clock, proposal: Proposal) -> None:
        """Work before the rounds of a lookahead iteration (the twin's refit); none by default."""
        return None

    # ------------------------------------------------------------------ the protocol
    def ready(self, num_timesteps: int) -> bool:
        """Whether warm-up is over: ``warmup_steps`` real steps done and :meth:`has_data`."""
        return num_timesteps >= max(1, self.config.warmup_steps) and self.has_data()

    def shares_order(self, num_timesteps: int) -> bool:
        return self.config.experimental.shared_order and self.ready(num_timesteps)

    def propose(self, pi_k: Mapping[str, Agent], order: Sequence[str] | None, clock: Clock) -> Proposal:
        active = self.ready(clock.num_timesteps)
        proposal = Proposal(dict(pi_k), logs={"active": float(active)})
        self._step = None
        if not active:
            return proposal
        self.prepare(clock, proposal)
        policies = pi_k
        with clock.phase("lookahead"):
            for _ in range(self.config.lookahead_steps):
                policies, proposal.update = self.lookahead_round(policies, order, clock, proposal)
        proposal.lookahead = policies
        proposal.behaviour = self.behaviour(pi_k, policies, order)
        proposal.logs["scale"] = self.scale
        if isinstance(self.config.lookahead_scale, AutoScale):
            self._step = (clone_models(pi_k), policies)
        return proposal

    def observe(self, batch: RolloutBatch, pi_k1: Mapping[str, Agent]) -> Logs:
        logs = self.take_in(batch, pi_k1)
        if self._step is not None:
            start, ahead = (action_distributions(models, batch) for models in self._step)
            self.observe_scale(best_scale(steps(start, action_distributions(pi_k1, batch)), steps(start, ahead)))
            self._step = None
        return logs

    @property
    def scale(self) -> float:
        """alpha of mu = pi^k + alpha (pi~ - pi^k): ``lookahead_scale``, or its :class:`AutoScale` estimate."""
        scale = self.config.lookahead_scale
        if not isinstance(scale, AutoScale):
            return float(scale)
        ema, count = self.scale_state["ema"], self.scale_state["count"]
        return 1.0 if count == 0 else ema / (1 - scale.ema**count)

    def observe_scale(self, alpha_star: float) -> None:
        """Record one measurement of alpha* (clipped to [0, 1]; NaN ignored) in the EMA."""
        if math.isnan(alpha_star):
            return
        beta = self.config.lookahead_scale.ema
        self.scale_state["ema"] = beta * self.scale_state["ema"] + (1 - beta) * min(1.0, max(0.0, alpha_star))
        self.scale_state["count"] += 1

    def behaviour(
        self, start: Mapping[str, Agent], lookahead: Mapping[str, Agent], order: Sequence[str] | None
    ) -> dict[str, Agent]:
        """mu: pi^k + alpha (pi~ - pi^k) (pi~ itself at alpha = 1); with ``first_agent="start"`` the
        order's first agent acts with a copy of pi^k (a copy, so that mu stays pi^k after the real
        update changes the start policies in place)."""
        alpha = self.scale
        mu = dict(lookahead) if alpha == 1.0 else interpolate_policies(start, lookahead, alpha)
        if self.config.experimental.first_agent == "start":
            first = order[0]
            mu[first] = clone_models({first: start[first]})[first]
        return mu

    # ------------------------------------------------------------------ state
    @abstractmethod
    def memory_state(self) -> dict[str, Any]:
        """The kind's own in-memory state (see :meth:`state_dict`)."""

    @abstractmethod
    def load_memory_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`memory_state`."""

    @abstractmethod
    def write_memory(self, folder: Path) -> None:
        """Write the kind's files into a checkpoint folder."""

    @abstractmethod
    def read_memory(self, folder: Path) -> None:
        """Restore :meth:`write_memory`'s files."""

    def state_dict(self) -> dict[str, Any]:
        """The scale's EMA and the kind's memory (the twin's model and RNG, or the last step's policies)."""
        return {"scale": dict(self.scale_state), "twin": self.memory_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.scale_state = dict(state["scale"])
        self.load_memory_state(state["twin"])

    def write(self, folder: Path) -> None:
        """The scale's EMA (JSON) and the kind's files."""
        (folder / SCALE_FILE).write_text(json.dumps(self.scale_state))
        self.write_memory(folder)

    def read(self, folder: Path) -> None:
        """Restore :meth:`write`'s files (a checkpoint without a scale file starts the EMA afresh)."""
        if (folder / SCALE_FILE).is_file():
            self.scale_state = json.loads((folder / SCALE_FILE).read_text())
        self.read_memory(folder)

    def close(self) -> None:
        """Release the kind's envs (none by default)."""
        return None


@th.no_grad()
def interpolate_policies(start: Mapping[str, Agent], lookahead: Mapping[str, Agent], alpha: float) -> dict[str, Agent]:
    """Copies of ``lookahead`` whose policy parameters are ``start + alpha (lookahead - start)``."""
    out = clone_models(lookahead)
    for agent, model in out.items():
        model.policy.load_state_dict(
            lerp_states(start[agent].policy.state_dict(), lookahead[agent].policy.state_dict(), alpha)
        )
    return out


def lerp_states(begin: Mapping[str, th.Tensor], end: Mapping[str, th.Tensor], alpha: float) -> dict[str, th.Tensor]:
    """``begin + alpha (end - begin)`` for every floating tensor of two state_dicts (others: ``end``'s)."""
    return {
        key: begin[key] + alpha * (end[key] - begin[key]) if end[key].is_floating_point() else end[key] for key in end
    }
