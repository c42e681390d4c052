"""Teammate lookahead (paper Algorithm 1; Algorithm 2 with HAPPO): its settings and the twin forecasts.

A lookahead iteration calls the update operator psi twice: ``pi~ = psi(pi^k, pi^k)`` on twin data, on a
throw-away copy of the actors with the real critic only read (:meth:`TwinForecast.lookahead_round`),
then ``pi^{k+1} = psi(mu, pi^k)`` on real data sampled by ``mu = pi~`` (``Trainer._iteration``). This
module holds :class:`LookaheadConfig`, the forecasts that make pi~ on a twin's data
(:class:`LearnedTwinForecast`, :class:`OracleTwinForecast`) and :func:`make_forecast`, which builds the
forecast of a config; the twin itself is :mod:`~marl_lookahead.algos.twin`, the twin-free forecasts
(``"last_step"``, ``"random_direction"``) :mod:`~marl_lookahead.algos.twin_free`, the protocol and mu
:mod:`~marl_lookahead.algos.forecast`, the ``lookahead/`` measurements :mod:`~marl_lookahead.algos.probes`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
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
from marl_lookahead.algos.policies import Agent, clone_models
from marl_lookahead.algos.returns import ADVANTAGE_MODES
from marl_lookahead.algos.rollout import RolloutBatch
from marl_lookahead.algos.twin import LearnedTwin, Logs, OracleTwin, Twin
from marl_lookahead.algos.twin_free import LastStep, RandomDirection
from marl_lookahead.algos.update import CLIP_AROUND, UpdateConfig, UpdateStats, fit_critic, update_in_place
from marl_lookahead.algos.utils import check_positive, timed

MODELS = ("learned", "oracle")
FORECASTS = ("twin", "last_step", "random_direction")
TWIN_FREE = ("last_step", "random_direction")  # the forecasts that need no twin
FIRST_AGENT = ("lookahead", "start")
LOOKAHEAD_CRITIC = ("real", "copy")
RANDOM_DIRECTION_SEED_OFFSET = 104_729  # forecast="random_direction" draws from seed + this
# the settings of pi~'s psi pass on twin data: with a twin-free forecast, which runs none, only their class defaults
_TWIN_PASS_LEVERS = (
    "lookahead_rollouts", "lookahead_epochs", "lookahead_learning_rate", "lookahead_clip_range",
    "lookahead_target_kl", "lookahead_ensemble", "lookahead_critic", "lookahead_critic_epochs", "model",
)  # fmt: skip
_SIZES = (
    "model_rollouts", "model_horizon", "start_window", "buffer_size", "fit_steps", "fit_every",
    "fit_batch_size", "fit_holdout",
)  # fmt: skip


@dataclass(frozen=True)
class LookaheadConfig:
    """Every setting of the lookahead. ``Trainer(..., lookahead=True)`` uses :meth:`for_env`.

    The class defaults are the MA-MuJoCo ones of the presets' ``"harl"`` regime, sized so that a
    lookahead iteration on HalfCheetah 2x3 costs at most twice a HAPPO iteration on one CPU core
    (``benchmarks/train_throughput.py --lookahead`` measures it); HalfCheetah 2x3's default regime,
    grl2, sets 400 x 10 model rollouts and 5 lookahead epochs (:meth:`for_env`).

    :param lookahead_steps: L, rounds of psi in the twin, each from the newest pi~ (paper C.2);
        0 turns the lookahead off (the trainer is then plain MAPPO / HAPPO).
    :param forecast: where pi~ comes from. ``"twin"``: pi~ = psi(pi^k, pi^k) on the twin's data (the
        paper). ``"last_step"`` (beyond the paper, a twin-free control): pi~ = pi^k + (pi^k - pi^{k-1})
        in parameter space, the last real step repeated. ``"random_direction"`` (the other twin-free
        control): pi~ = pi^k + a step in a uniformly random direction of each agent's actor parameters
        (:class:`RandomDirection`) whose norm is that of the agent's last real step there. Neither
        builds, fits or rolls out a twin, and there is no second psi pass, so a lookahead iteration
        costs about a plain one; both need ``lookahead_steps=1`` and refuse the twin pass's levers
        (``lookahead_rollouts``, ``_epochs``, ``_learning_rate``, ``_clip_range``, ``_target_kl``,
        ``_ensemble``, ``_critic``, ``_critic_epochs``, ``model``) at anything but their class defaults;
        the twin's sizes are unused. Their first lookahead iteration is the first after warm-up with two
        real updates behind it.
    :param model: ``"learned"`` (the dynamics-ensemble twin fitted on the replay buffer) or
        ``"oracle"`` (copies of the real env started from the current real states; their steps are
        not counted: an upper bound on what a perfect model gives).
    :param warmup_steps: real steps of plain ``psi(pi^k, pi^k)`` before the first lookahead iteration
        (the first iteration is always plain: the buffer is empty).
    :param model_rollouts: parallel model trajectories per round.
    :param model_horizon: steps of each model trajectory (truncated there, bootstrapped by the critic).
    :param start_window: model trajectories start from states of the newest this many real transitions.
    :param buffer_size: replay buffer capacity, in real transitions.
    :param fit_steps: gradient steps of the incremental model fit in each lookahead iteration.
    :param fit_every: the incremental fit runs in the lookahead iterations whose index (the trainer's
        ``iteration``, 0-based) is a multiple of this; the others roll out the model as it is (the
        first fit always runs). 1: every iteration (the paper); 2 halves the refit's cost.
    :param first_fit_epochs: the first fit, when warm-up ends, runs until early stopping, at most this
        many epochs (None: no cap).
    :param fit_batch_size: model minibatch size.
    :param fit_holdout: at most this many buffer rows are held out to evaluate the model (early
        stopping, elites, the holdout diagnostics) in each fit.
    :param model_kwargs: arguments of :meth:`DynamicsEnsemble.for_env` (``members``, ``elites``,
        ``hidden``, ``lr``, ...; a dict given here replaces the default one); ``seed`` defaults to the
        trainer's.
    :param sample_model: model steps draw from a random elite's Gaussian (False: the elites' mean).
    :param max_disagreement: a model trajectory is cut (truncated, bootstrapped) where the ensemble
        disagreement exceeds this; None: never.
    :param clip_around: trust region of the real update around pi^k (``"start"``, with behaviour weight
        pi^k_i / mu_i) or around mu (``"behaviour"``, plain PPO ratio pi_i / mu_i).
    :param is_clip: upper bound of the behaviour weight pi^k_i / mu_i; None: exact (J(pi, mu)).
    :param factor_clip: HAPPO's factor over preceding agents (measured against mu) is clipped to
        ``[1 / factor_clip, factor_clip]``; None: not clipped.
    :param rho_bar: V-trace truncation of the joint ratio prod_i pi^k_i / mu_i in the TD term.
    :param c_bar: V-trace truncation of the joint ratio in the trace.
    :param advantage: ``"action"`` or ``"lambda"``, see :func:`~marl_lookahead.algos.returns.vtrace`.

    Levers that denoise pi~ (beyond the paper; each class default is the paper's setting, which
    :meth:`paper` pins whatever a preset sets, e.g. grl2's ``lookahead_epochs=5``):

    :param lookahead_rollouts: twin data per lookahead round as a multiple of the real batch
        (``n_envs * n_steps``): ``ceil(lookahead_rollouts * real batch / model_horizon)`` model
        trajectories, and the lookahead minibatches grow by the same factor so the lookahead takes the
        real update's number of gradient steps on less noisy gradients; None: ``model_rollouts``.
    :param lookahead_epochs: epochs of the lookahead update (None: each agent's ``n_epochs``).
    :param lookahead_learning_rate: constant learning rate of the lookahead update (None: the agent's).
    :param lookahead_clip_range: constant PPO clip of the lookahead update (None: the agent's).
    :param lookahead_target_kl: trust region of pi~ around pi^k: the lookahead update's epochs stop
        early, SB3's ``target_kl`` rule on the copies, before a minibatch step whose estimated
        KL(pi^k || pi) on that minibatch of twin data exceeds 1.5 x this (None: the agents' own
        ``target_kl``, SB3's default None: no early stop). Logged as ``lookahead/<agent>/lookahead_kl``
        (over the whole twin batch).
    :param lookahead_ensemble: K >= 1 lookahead policies, each from pi^k on its own twin batch, averaged
        in parameter space (every policy parameter, log_std included) into pi~.
    :param lookahead_scale: alpha: the behaviour is mu = pi^k + alpha (pi~ - pi^k) in parameter
        space (1: mu = pi~, the paper; a negative alpha is a control experiment: alpha = -1 is a step
        of pi~'s size, to first order in the KL metric, in the opposite direction); ``"auto"``: alpha
        is the bias-corrected EMA (weight ``scale_ema`` on the past) of the measured
        alpha* = <Delta, Delta~> / |Delta~|^2 (Delta the real step, Delta~ the lookahead step, in pi^k's
        local KL metric), each measurement clipped to [0, 1]; 1 until the first measurement. Logged as
        ``lookahead/scale`` (alpha* as ``scale_star``).
    :param scale_ema: the EMA's weight on the past for ``lookahead_scale="auto"``, in [0, 1).
    :param shared_order: HAPPO only: one agent order per iteration, drawn before the lookahead and used
        by both psi passes (the paper's Algorithm 2); False: each pass draws its own (the paper's
        pseudo-code is silent; this library's earlier behaviour).
    :param first_agent: HAPPO only, needs ``shared_order``: ``"start"`` makes the first agent of the
        order act with pi^k in the real rollout (its lookahead would inform no teammate: agents after
        it see it through the factor M); ``"lookahead"``: it acts with pi~ like the others.
    :param lookahead_critic: ``"real"``: pi~'s update reads the real critic; ``"copy"``: a throw-away
        copy of the critic is first fitted on the twin batch's targets and pi~'s update reads it
        (MAPPO / HAPPO; the real critic is never changed by the lookahead).
    :param lookahead_critic_epochs: epochs of the critic copy's fit (None: the critic's ``n_epochs``;
        the copy starts from the real critic, so one epoch is a fine-tune on the twin's targets).
    :param diagnostic_every: every this many iterations log the noise floor (``lookahead/
        kl_gain_floor``, ``step_cosine_floor``: two throw-away copies of the real update on the two
        halves of the real batch, split by env copy; see :mod:`~marl_lookahead.algos.diagnostics`);
        0 (default, as they cost about one extra actor update): never. They use their own RNG, so
        training is unchanged; they need ``n_envs >= 2``. With ``lookahead_steps=0`` training is plain
        and only these diagnostics run. ``step_cosine``, ``scale_star`` (alpha*) and
        ``kl_gain_lookahead`` (pi~'s own gain over every agent, the one to read against
        ``kl_gain_floor``) are cheap and logged in every lookahead iteration.
    """

    lookahead_steps: int = 1
    forecast: str = "twin"
    model: str = "learned"
    warmup_steps: int = 50_000
    model_rollouts: int = 256
    model_horizon: int = 15
    start_window: int = 1_000
    buffer_size: int = 50_000
    fit_steps: int = 40
    fit_every: int = 1
    first_fit_epochs: int | None = 50
    fit_batch_size: int = 256
    fit_holdout: int = 1_000
    model_kwargs: dict[str, Any] = field(default_factory=lambda: {"members": 5, "elites": 3, "hidden": [128, 128, 128]})
    sample_model: bool = True
    max_disagreement: float | None = None
    clip_around: str = "start"
    is_clip: float | None = None
    factor_clip: float | None = None
    rho_bar: float = 1.0
    c_bar: float = 1.0
    advantage: str = "action"
    lookahead_rollouts: float | None = None
    lookahead_epochs: int | None = None
    lookahead_learning_rate: float | None = None
    lookahead_clip_range: float | None = None
    lookahead_target_kl: float | None = None
    lookahead_ensemble: int = 1
    lookahead_scale: float | str = 1.0
    scale_ema: float = 0.9
    shared_order: bool = False
    first_agent: str = "lookahead"
    lookahead_critic: str = "real"
    lookahead_critic_epochs: int | None = None
    diagnostic_every: int = 0

    def __post_init__(self) -> None:
        choices = (
            ("forecast", FORECASTS), ("model", MODELS), ("clip_around", CLIP_AROUND), ("advantage", ADVANTAGE_MODES),
            ("first_agent", FIRST_AGENT), ("lookahead_critic", LOOKAHEAD_CRITIC),
        )  # fmt: skip
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is not allowed; use one of {allowed}")
        for name in ("lookahead_steps", "warmup_steps", "diagnostic_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name}={value!r} is not allowed; it must be an int >= 0")
        for name in _SIZES:
            check_positive(name, getattr(self, name), integer=True)
        if self.first_fit_epochs is not None:
            check_positive("first_fit_epochs", self.first_fit_epochs, integer=True)
        if self.max_disagreement is not None:
            check_positive("max_disagreement", self.max_disagreement)
        for name in ("lookahead_rollouts", "lookahead_learning_rate", "lookahead_clip_range", "lookahead_target_kl"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name))
        for name in ("lookahead_epochs", "lookahead_critic_epochs"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name), integer=True)
        if self.lookahead_critic_epochs is not None and self.lookahead_critic != "copy":
            raise ValueError(
                f"lookahead_critic_epochs={self.lookahead_critic_epochs!r} is not allowed with "
                f"lookahead_critic={self.lookahead_critic!r}: only a critic copy is fitted; set lookahead_critic='copy'"
            )
        check_positive("lookahead_ensemble", self.lookahead_ensemble, integer=True)
        if isinstance(self.lookahead_scale, str) and self.lookahead_scale != "auto":
            raise ValueError(f"lookahead_scale={self.lookahead_scale!r} is not allowed; use a nonzero number or 'auto'")
        if self.lookahead_scale != "auto" and (
            isinstance(self.lookahead_scale, bool)
            or not isinstance(self.lookahead_scale, (int, float, np.integer, np.floating))
            or not math.isfinite(self.lookahead_scale)
            or self.lookahead_scale == 0
        ):
            raise ValueError(
                f"lookahead_scale={self.lookahead_scale!r} is not allowed; use a finite nonzero number "
                "(> 0 along pi~'s step, < 0 the reflected control) or 'auto'"
            )
        if (
            isinstance(self.scale_ema, bool)
            or not isinstance(self.scale_ema, (int, float))
            or not (0 <= self.scale_ema < 1)
        ):
            raise ValueError(f"scale_ema={self.scale_ema!r} is not allowed; it must be a number in [0, 1)")
        if not isinstance(self.shared_order, bool):
            raise ValueError(f"shared_order={self.shared_order!r} is not allowed; use True or False")
        if self.first_agent == "start" and not self.shared_order:
            raise ValueError(
                "first_agent='start' is not allowed with shared_order=False: the first agent of the order is "
                "only known before the real rollout when one order serves both passes; set shared_order=True"
            )
        if self.forecast in TWIN_FREE:
            self._check_twin_free()
        if not isinstance(self.model_kwargs, Mapping):
            raise TypeError(
                f"model_kwargs={self.model_kwargs!r} is not allowed; use a dict of DynamicsEnsemble.for_env arguments"
            )
        self.off_policy_config(UpdateConfig())  # checks is_clip, factor_clip, rho_bar and c_bar

    def _check_twin_free(self) -> None:
        """``forecast="last_step"`` / ``"random_direction"`` run no psi pass on twin data: refuse the
        settings of one."""
        if self.lookahead_steps > 1:
            raise ValueError(
                f"lookahead_steps={self.lookahead_steps} is not allowed with forecast={self.forecast!r}: it "
                "takes one step of the last real step's size; use lookahead_steps=1 (or 0: off)"
            )
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        for name in _TWIN_PASS_LEVERS:
            default = defaults[name]
            if getattr(self, name) != default:
                raise ValueError(
                    f"{name}={getattr(self, name)!r} is not allowed with forecast={self.forecast!r}: it sets "
                    f"pi~'s psi pass on twin data, which {self.forecast} does not run; set {name}={default!r}"
                )

    @classmethod
    def paper(cls, env_id: str | None = None, *, regime: str | None = None, **overrides: Any) -> LookaheadConfig:
        """The paper's faithful lookahead (Algorithms 1-2): :meth:`for_env` (``env_id``'s preset under
        ``regime``, None: its default; class defaults without ``env_id``) with every lever off:
        one pi~ on ``model_rollouts`` twin trajectories with the real update's epochs, learning rate and
        clip (``lookahead_epochs`` None, so grl2's 5 lookahead epochs become its 5 real epochs), mu = pi~
        for every agent, an order per psi pass, the real critic; then ``overrides``. The twin's sizes
        (rollouts, horizon, warm-up, model) stay the regime's."""
        faithful = dict(
            forecast="twin", lookahead_rollouts=None, lookahead_epochs=None, lookahead_learning_rate=None,
            lookahead_clip_range=None, lookahead_target_kl=None, lookahead_ensemble=1, lookahead_scale=1.0,
            shared_order=False, first_agent="lookahead", lookahead_critic="real", lookahead_critic_epochs=None,
        )  # fmt: skip
        base = cls.for_env(env_id, regime=regime) if env_id is not None else cls()
        return dataclasses.replace(base, **{**faithful, **overrides})

    @classmethod
    def for_env(cls, env_id: str, *, regime: str | None = None, **overrides: Any) -> LookaheadConfig:
        """The defaults for ``env_id`` (what ``Trainer(env_id, lookahead=True)`` uses): the ``lookahead``
        part of its preset under ``regime`` (None: the task's default regime, see
        :func:`~marl_lookahead.algos.presets.presets`; HalfCheetah 2x3: grl2's 400 x 10 model rollouts and
        5 lookahead epochs; ``regime="harl"`` and the other MA-MuJoCo tasks: the class defaults; one
        iteration of warm-up and a tiny model on the toy games; class defaults for envs without a
        preset), then ``overrides``."""
        from marl_lookahead.algos.presets import lookahead_preset

        return cls(**{**lookahead_preset(env_id, regime), **overrides})

    def off_policy_config(self, on_policy: UpdateConfig) -> UpdateConfig:
        """The config of the real update of a lookahead iteration, psi(mu, pi^k) with mu = pi~:
        ``on_policy``'s algo, gamma and lambda with these V-trace and trust-region settings."""
        names = ("clip_around", "is_clip", "factor_clip", "rho_bar", "c_bar", "advantage")
        return dataclasses.replace(on_policy, **{name: getattr(self, name) for name in names})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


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
            if clock.iteration % self.config.fit_every and self.twin.is_fitted:
                proposal.logs["model_refit"] = 0.0
            else:
                proposal.logs.update({**self.twin.fit(), "model_refit": 1.0})

    def lookahead_round(
        self, start: Mapping[str, Agent], order: Sequence[str] | None, clock: Clock, proposal: Proposal
    ) -> tuple[dict[str, Agent], UpdateStats | None]:
        """One round of pi~ = psi(start, start) on twin data (the class); returns ``(pi~, the first
        member's stats)``, the members' rollout logs (the last member's) in ``proposal.logs``."""
        cfg, (critic, rng, config), times = self.config, self.psi, proposal.times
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
        cfg = self.config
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
    """``model="learned"``: the twin is a :class:`~marl_lookahead.algos.twin.LearnedTwin`, a dynamics
    ensemble fitted on a replay buffer of the real transitions (seeded by ``seed``)."""

    def __init__(self, config: LookaheadConfig, setting: ForecastSetting) -> None:
        n_rollouts = twin_rollouts(config, setting.real_batch_size)
        twin = LearnedTwin(
            setting.env_id, setting.env_kwargs, setting.base_seed, n_rollouts, config, setting.normalizer
        )
        super().__init__(config, twin, setting.psi, setting.real_batch_size)


class OracleTwinForecast(TwinForecast):
    """``model="oracle"``: the twin is an :class:`~marl_lookahead.algos.twin.OracleTwin`, copies of the real
    env started from the real envs' current states (an upper bound on what a perfect model gives)."""

    def __init__(self, config: LookaheadConfig, setting: ForecastSetting) -> None:
        n_rollouts = twin_rollouts(config, setting.real_batch_size)
        twin = OracleTwin(
            setting.env_id, setting.env_kwargs, setting.base_seed, n_rollouts, config.model_horizon, setting.real,
            setting.normalizer,
        )  # fmt: skip
        super().__init__(config, twin, setting.psi, setting.real_batch_size)


def twin_rollouts(config: LookaheadConfig, real_batch_size: int) -> int:
    """Model trajectories per twin batch: ``model_rollouts``, or ``ceil(lookahead_rollouts * real batch /
    model_horizon)``."""
    if config.lookahead_rollouts is None:
        return config.model_rollouts
    return math.ceil(config.lookahead_rollouts * real_batch_size / config.model_horizon)


def _last_step(config: LookaheadConfig, setting: ForecastSetting) -> LastStep:
    return LastStep(config)


def _random_direction(config: LookaheadConfig, setting: ForecastSetting) -> RandomDirection:
    return RandomDirection(config, None if setting.seed is None else setting.seed + RANDOM_DIRECTION_SEED_OFFSET)


def _kind(config: LookaheadConfig) -> str:
    return config.model if config.forecast == "twin" else config.forecast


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
    return FORECAST_KINDS[_kind(config)](config, setting)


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
