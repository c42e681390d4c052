"""The lookahead's settings, by concept, and their validation.

:class:`LookaheadConfig` says what the forecast is and how far it steps (``forecast``,
``lookahead_steps``, ``lookahead_scale``, ``warmup_steps``) and groups the rest: the twin's model and
fit budget (:class:`TwinConfig`), the real update's V-trace and trust-region settings
(:class:`~marl_lookahead.algos.update.OffPolicyConfig`), the probes (:class:`ProbeConfig`) and the levers
the lookahead study measured without finding a use for them (:class:`ExperimentalLevers`).

Mappings (presets, run configs, sweep variants, ``Trainer(lookahead={...})``, saved ``trainer.json``)
go through :meth:`LookaheadConfig.from_dict`, the one conversion: it takes the nested form of
:meth:`LookaheadConfig.to_dict` and the flat one (every field by its own name at the top, with
``forecast="twin"`` + ``model=``, ``lookahead_scale="auto"`` + ``scale_ema=``), which is how the presets'
YAML, the CLI and configs written before the groups existed spell it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marl_lookahead.algos.update_config import OffPolicyConfig, UpdateConfig
from marl_lookahead.algos.utils import check_positive

FORECASTS = ("learned", "oracle", "last_step", "random_direction")
TWIN_FREE = ("last_step", "random_direction")  # the forecasts that need no twin
FIRST_AGENT = ("lookahead", "start")
LOOKAHEAD_CRITIC = ("real", "copy")
# the experimental levers that set pi~'s psi pass on twin data: a twin-free forecast runs none
_TWIN_PASS_LEVERS = (
    "lookahead_rollouts", "lookahead_epochs", "lookahead_learning_rate", "lookahead_clip_range",
    "lookahead_target_kl", "lookahead_ensemble", "lookahead_critic", "lookahead_critic_epochs",
)  # fmt: skip


@dataclass(frozen=True)
class AutoScale:
    """``lookahead_scale=AutoScale()``: alpha is the bias-corrected EMA of the measured
    alpha* = <Delta, Delta~> / |Delta~|^2 (Delta the real step, Delta~ the lookahead step, in pi^k's local
    KL metric), each measurement clipped to [0, 1]; 1 until the first measurement. Logged as
    ``lookahead/scale`` (alpha* as ``scale_star``). Spelled ``"auto"`` (with ``scale_ema``) in mappings.

    :param ema: the EMA's weight on the past, in [0, 1).
    """

    ema: float = 0.9

    def __post_init__(self) -> None:
        if isinstance(self.ema, bool) or not isinstance(self.ema, (int, float)) or not (0 <= self.ema < 1):
            raise ValueError(f"scale_ema={self.ema!r} is not allowed; it must be a number in [0, 1)")


@dataclass(frozen=True)
class TwinConfig:
    """The twin's model and fit budget (``forecast="learned"``; ``"oracle"`` reads only the rollout sizes).

    :param model_rollouts: parallel model trajectories per round.
    :param model_horizon: steps of each model trajectory (truncated there, bootstrapped by the critic).
    :param start_window: model trajectories start from states of the newest this many real transitions.
    :param buffer_size: replay buffer capacity, in real transitions.
    :param fit_steps: gradient steps of the incremental model fit in each lookahead iteration.
    :param fit_every: the incremental fit runs in the lookahead iterations whose index (the trainer's
        ``iteration``, 0-based) is a multiple of this; the others roll out the model as it is (the first
        fit always runs). 1: every iteration (the paper); 2 halves the refit's cost.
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
    """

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

    def __post_init__(self) -> None:
        for name in ("model_rollouts", "model_horizon", "start_window", "buffer_size", "fit_steps", "fit_every",
                     "fit_batch_size", "fit_holdout"):  # fmt: skip
            check_positive(name, getattr(self, name), integer=True)
        if self.first_fit_epochs is not None:
            check_positive("first_fit_epochs", self.first_fit_epochs, integer=True)
        if self.max_disagreement is not None:
            check_positive("max_disagreement", self.max_disagreement)
        if not isinstance(self.model_kwargs, Mapping):
            raise TypeError(
                f"model_kwargs={self.model_kwargs!r} is not allowed; use a dict of DynamicsEnsemble.for_env arguments"
            )


@dataclass(frozen=True)
class ProbeConfig:
    """The measurements beside the step (:mod:`~marl_lookahead.algos.probes`).

    :param diagnostic_every: every this many iterations log the noise floor (``lookahead/
        kl_gain_floor``, ``step_cosine_floor``: two throw-away copies of the real update on the two halves
        of the real batch, split by env copy; see :mod:`~marl_lookahead.algos.diagnostics`); 0 (default,
        as they cost about one extra actor update): never. They use their own RNG, so training is
        unchanged; they need ``n_envs >= 2``. With ``lookahead_steps=0`` training is plain and only they
        run. ``step_cosine``, ``scale_star`` (alpha*) and ``kl_gain_lookahead`` (pi~'s own gain over every
        agent, the one to read against ``kl_gain_floor``) are cheap and logged in every lookahead iteration.
    """

    diagnostic_every: int = 0

    def __post_init__(self) -> None:
        _check_count("diagnostic_every", self.diagnostic_every)


@dataclass(frozen=True)
class ExperimentalLevers:
    """Levers that change how pi~ is made and who acts with it, beyond the paper. The lookahead study
    (benchmarks/RESULTS.md, "Lookahead study") measured each and found none that beats the paper's
    lookahead beyond noise; every default is the paper's setting, and a twin-free forecast refuses those
    of pi~'s psi pass (all but ``shared_order`` and ``first_agent``) at anything else.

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
        ``target_kl``, SB3's default None: no early stop). Logged as ``lookahead/<agent>/lookahead_kl``.
    :param lookahead_ensemble: K >= 1 lookahead policies, each from pi^k on its own twin batch, averaged
        in parameter space (every policy parameter, log_std included) into pi~.
    :param shared_order: HAPPO only: one agent order per iteration, drawn before the lookahead and used
        by both psi passes (the paper's Algorithm 2); False: each pass draws its own.
    :param first_agent: HAPPO only, needs ``shared_order``: ``"start"`` makes the first agent of the
        order act with pi^k in the real rollout (its lookahead would inform no teammate); ``"lookahead"``:
        it acts with pi~ like the others.
    :param lookahead_critic: ``"real"``: pi~'s update reads the real critic; ``"copy"``: a throw-away
        copy of the critic is first fitted on the twin batch's targets and pi~'s update reads it (MAPPO /
        HAPPO; the real critic is never changed by the lookahead).
    :param lookahead_critic_epochs: epochs of the critic copy's fit (None: the critic's ``n_epochs``).
    """

    lookahead_rollouts: float | None = None
    lookahead_epochs: int | None = None
    lookahead_learning_rate: float | None = None
    lookahead_clip_range: float | None = None
    lookahead_target_kl: float | None = None
    lookahead_ensemble: int = 1
    shared_order: bool = False
    first_agent: str = "lookahead"
    lookahead_critic: str = "real"
    lookahead_critic_epochs: int | None = None

    def __post_init__(self) -> None:
        for name, allowed in (("first_agent", FIRST_AGENT), ("lookahead_critic", LOOKAHEAD_CRITIC)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is not allowed; use one of {allowed}")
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
        if not isinstance(self.shared_order, bool):
            raise ValueError(f"shared_order={self.shared_order!r} is not allowed; use True or False")
        if self.first_agent == "start" and not self.shared_order:
            raise ValueError(
                "first_agent='start' is not allowed with shared_order=False: the first agent of the order is "
                "only known before the real rollout when one order serves both passes; set shared_order=True"
            )


GROUPS = {"twin": TwinConfig, "real_update": OffPolicyConfig, "probes": ProbeConfig, "experimental": ExperimentalLevers}


@dataclass(frozen=True)
class LookaheadConfig:
    """Every setting of the lookahead. ``Trainer(..., lookahead=True)`` uses :meth:`for_env`; mappings
    of flat or nested keys go through :meth:`from_dict`.

    The class defaults are the MA-MuJoCo ones of the presets' ``"harl"`` regime with every experimental
    lever off, sized so that a lookahead iteration on HalfCheetah 2x3 costs at most twice a HAPPO
    iteration on one CPU core (``benchmarks/train_throughput.py --lookahead`` measures it);
    HalfCheetah 2x3's default regime, grl2, sets 400 x 10 model rollouts and 5 lookahead epochs
    (:meth:`for_env`).

    :param forecast: where pi~ comes from. ``"learned"``: pi~ = psi(pi^k, pi^k) on data of the
        dynamics-ensemble twin fitted on the replay buffer (the paper). ``"oracle"``: the same on copies
        of the real env started from the current real states, their steps not counted (an upper bound on
        what a perfect model gives). ``"last_step"`` (a twin-free control): pi~ = pi^k + (pi^k - pi^{k-1})
        in parameter space, the last real step repeated. ``"random_direction"`` (the other twin-free
        control): pi~ = pi^k + a step in a uniformly random direction of each agent's actor parameters
        whose norm is that of the agent's last real step there. The twin-free ones build, fit and roll
        out no twin and run no second psi pass, so a lookahead iteration costs about a plain one; they
        need ``lookahead_steps=1`` and refuse the experimental levers of pi~'s psi pass; their first
        lookahead iteration is the first after warm-up with two real updates behind it.
    :param lookahead_steps: L, rounds of psi in the twin, each from the newest pi~ (paper C.2);
        0 turns the lookahead off (the trainer is then plain MAPPO / HAPPO).
    :param lookahead_scale: alpha: the behaviour is mu = pi^k + alpha (pi~ - pi^k) in parameter space (1:
        mu = pi~, the paper; a negative alpha is a control experiment: alpha = -1 is a step of pi~'s size,
        to first order in the KL metric, in the opposite direction), or :class:`AutoScale` (alpha estimated
        from the measured steps). Logged as ``lookahead/scale``.
    :param warmup_steps: real steps of plain ``psi(pi^k, pi^k)`` before the first lookahead iteration
        (the first iteration is always plain: the buffer is empty).
    :param twin: the twin's model and fit budget.
    :param real_update: the V-trace and trust-region settings of the real update psi(mu, pi^k) of a
        lookahead iteration (:class:`~marl_lookahead.algos.update.OffPolicyConfig`).
    :param probes: the measurements beside the step.
    :param experimental: the levers the study found no use for.
    """

    forecast: str = "learned"
    lookahead_steps: int = 1
    lookahead_scale: float | AutoScale = 1.0
    warmup_steps: int = 50_000
    twin: TwinConfig = field(default_factory=TwinConfig)
    real_update: OffPolicyConfig = field(default_factory=OffPolicyConfig)
    probes: ProbeConfig = field(default_factory=ProbeConfig)
    experimental: ExperimentalLevers = field(default_factory=ExperimentalLevers)

    def __post_init__(self) -> None:
        if self.forecast not in FORECASTS:
            raise ValueError(f"forecast={self.forecast!r} is not allowed; use one of {FORECASTS}")
        for name in ("lookahead_steps", "warmup_steps"):
            _check_count(name, getattr(self, name))
        for name, kind in GROUPS.items():
            if type(getattr(self, name)) is not kind:
                raise TypeError(f"{name}={getattr(self, name)!r} is not allowed; use a {kind.__name__}")
        scale = self.lookahead_scale
        if not isinstance(scale, AutoScale) and (
            isinstance(scale, bool)
            or not isinstance(scale, (int, float, np.integer, np.floating))
            or not math.isfinite(scale)
            or scale == 0
        ):
            raise ValueError(
                f"lookahead_scale={scale!r} is not allowed; use a finite nonzero number (> 0 along pi~'s step, "
                "< 0 the reflected control) or AutoScale() ('auto' in a mapping)"
            )
        if self.forecast in TWIN_FREE:
            self._check_twin_free()

    def _check_twin_free(self) -> None:
        """``forecast="last_step"`` / ``"random_direction"`` run no psi pass on twin data: refuse the
        settings of one."""
        if self.lookahead_steps > 1:
            raise ValueError(
                f"lookahead_steps={self.lookahead_steps} is not allowed with forecast={self.forecast!r}: it "
                "takes one step of the last real step's size; use lookahead_steps=1 (or 0: off)"
            )
        paper = ExperimentalLevers()
        for name in _TWIN_PASS_LEVERS:
            value, default = getattr(self.experimental, name), getattr(paper, name)
            if value != default:
                raise ValueError(
                    f"{name}={value!r} is not allowed with forecast={self.forecast!r}: it sets pi~'s psi pass "
                    f"on twin data, which {self.forecast} does not run; set {name}={default!r}"
                )

    def check_trainer(self, algo: str, n_envs: int) -> None:
        """The settings that depend on the trainer: the HAPPO-order levers need HAPPO, the critic copy a
        centralized critic, the noise floor two env copies."""
        levers = self.experimental
        for name, plain in (("shared_order", False), ("first_agent", "lookahead")):
            if algo != "happo" and getattr(levers, name) != plain:
                raise ValueError(
                    f"lookahead {name}={getattr(levers, name)!r} is not allowed with algo={algo!r}: only "
                    f"HAPPO updates agents in an order; use {name}={plain!r}"
                )
        every = self.probes.diagnostic_every
        if every > 0 and n_envs < 2:
            raise ValueError(
                f"lookahead diagnostic_every={every} is not allowed with n_envs={n_envs}: "
                "the noise floor splits the real batch by env copy; use n_envs >= 2 or diagnostic_every=0"
            )
        if algo == "ippo" and levers.lookahead_critic == "copy":
            raise ValueError(
                "lookahead_critic='copy' is not allowed with algo='ippo': it copies the centralized critic, "
                "which IPPO does not have; use lookahead_critic='real'"
            )

    @property
    def is_twin(self) -> bool:
        """Whether pi~ comes from a twin (``"learned"`` or ``"oracle"``)."""
        return self.forecast not in TWIN_FREE

    def off_policy_config(self, on_policy: UpdateConfig) -> UpdateConfig:
        """The config of the real update of a lookahead iteration, psi(mu, pi^k) with mu = pi~:
        ``on_policy``'s algo, gamma, lambda and penalty with :attr:`real_update`'s settings."""
        return dataclasses.replace(on_policy, **_fields(self.real_update))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LookaheadConfig:
        """The config of a mapping of nested (:meth:`to_dict`) or flat keys, or both: within one mapping a
        flat key wins over its group's entry. Flat keys are the field names of the groups, and the
        spellings of configs written before the groups: ``forecast="twin"`` with ``model="learned"`` /
        ``"oracle"`` (the forecast's name now), ``lookahead_scale="auto"`` with ``scale_ema`` (an
        :class:`AutoScale`). Unknown keys raise ``ValueError`` naming them."""
        flat = _flatten(data)
        groups: dict[str, dict[str, Any]] = {name: {} for name in GROUPS}
        top = {}
        for key, value in flat.items():
            owner = _OWNER.get(key)
            if owner is None:
                top[key] = value
            else:
                groups[owner][key] = value
        forecast = _forecast(top.pop("forecast", None), top.pop("model", None))
        scale = _scale(top.pop("lookahead_scale", 1.0), top.pop("scale_ema", None))
        return cls(
            forecast=forecast,
            lookahead_scale=scale,
            **top,
            **{name: GROUPS[name](**values) for name, values in groups.items()},
        )

    def to_dict(self) -> dict[str, Any]:
        """The nested JSON-ready form (:meth:`from_dict` reads it back); an :class:`AutoScale` is written
        as ``{"ema": ...}``."""
        return dataclasses.asdict(self)

    @classmethod
    def for_env(cls, env_id: str, *, regime: str | None = None, **overrides: Any) -> LookaheadConfig:
        """The defaults for ``env_id`` (what ``Trainer(env_id, lookahead=True)`` uses): the ``lookahead``
        part of its preset under ``regime`` (None: the task's default regime, see
        :func:`~marl_lookahead.algos.presets.presets`; HalfCheetah 2x3: grl2's 400 x 10 model rollouts and
        5 lookahead epochs; ``regime="harl"`` and the other MA-MuJoCo tasks: the class defaults; one
        iteration of warm-up and a tiny model on the toy games; class defaults for envs without a
        preset), then ``overrides`` (flat or nested keys, or whole groups, as :meth:`from_dict` takes them)."""
        from marl_lookahead.algos.presets import lookahead_preset

        return cls.from_dict(_merge(lookahead_preset(env_id, regime), overrides))

    @classmethod
    def without_levers(
        cls, env_id: str | None = None, *, regime: str | None = None, **overrides: Any
    ) -> LookaheadConfig:
        """The paper's lookahead as written (Algorithms 1-2): :meth:`for_env` (``env_id``'s preset under
        ``regime``, None: its default; class defaults without ``env_id``) with the learned twin (or the
        preset's oracle), alpha = 1 and every experimental lever off (so grl2's 5 lookahead epochs
        become its 5 real epochs), then ``overrides``. The twin's sizes and warm-up stay the regime's."""
        base = cls.for_env(env_id, regime=regime) if env_id is not None else cls()
        plain = dataclasses.replace(
            base, forecast=base.forecast if base.is_twin else "learned", lookahead_scale=1.0,
            experimental=ExperimentalLevers(),
        )  # fmt: skip
        return cls.from_dict(_merge(plain.to_dict(), overrides))


def lookahead_of(lookahead: bool | LookaheadConfig | Mapping[str, Any], env_id: str) -> LookaheadConfig | None:
    """The config of the Trainer's ``lookahead`` argument: None for False, :meth:`LookaheadConfig.for_env`
    for True, a mapping's keys (flat or nested) over ``env_id``'s preset, a config as it is."""
    if isinstance(lookahead, LookaheadConfig):
        return lookahead
    if isinstance(lookahead, bool):
        return LookaheadConfig.for_env(env_id) if lookahead else None
    if isinstance(lookahead, Mapping):  # flat or nested keys over the env's preset
        return LookaheadConfig.for_env(env_id, **lookahead)
    raise TypeError(
        f"lookahead={lookahead!r} is not allowed; use True, False, a LookaheadConfig or a dict of its fields"
    )


_OWNER = {f.name: group for group, kind in GROUPS.items() for f in dataclasses.fields(kind)}
LEGACY_KEYS = ("model", "scale_ema")  # flat spellings that are no field of their own
KEYS = tuple(f.name for f in dataclasses.fields(LookaheadConfig)) + tuple(_OWNER) + LEGACY_KEYS


def _fields(instance: Any) -> dict[str, Any]:
    """A dataclass's fields, one level deep (nested values as they are)."""
    return {f.name: getattr(instance, f.name) for f in dataclasses.fields(instance)}


def _flatten(data: Mapping[str, Any]) -> dict[str, Any]:
    """Flat keys of a mapping whose group entries are mappings or group instances; a flat key given at the
    top wins over the same field inside its group."""
    if not isinstance(data, Mapping):
        raise TypeError(f"a lookahead config must be a mapping of its fields, got {data!r}")
    inner, top = {}, {}
    for key, value in data.items():
        if key in GROUPS:
            kind = GROUPS[key]
            if not isinstance(value, (Mapping, kind)):
                raise TypeError(f"{key}={value!r} is not allowed; use a {kind.__name__} or a mapping of its fields")
            values = value if isinstance(value, Mapping) else _fields(value)
            unknown = sorted(name for name in values if _OWNER.get(name) != key)
            if unknown:
                allowed = [f.name for f in dataclasses.fields(kind)]
                raise ValueError(f"lookahead {key} keys {unknown} are not allowed; use some of {allowed}")
            inner.update(values)
        elif key in KEYS:
            top[key] = value
        else:
            raise ValueError(f"lookahead key {key!r} is not allowed; use one of {sorted(KEYS)}")
    return {**inner, **top}


def _merge(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The flat keys of ``base`` with ``overrides``' over them; a ``model=`` override (the spelling of
    before the groups) replaces ``base``'s forecast, and a ``forecast=`` override ``base``'s model."""
    flat, changes = _flatten(base), _flatten(overrides)
    for given, replaced in (("model", "forecast"), ("forecast", "model")):
        if given in changes and replaced not in changes:
            flat.pop(replaced, None)
    return {**flat, **changes}


def _forecast(forecast: str | None, model: str | None) -> str:
    """The forecast's name from the flat spellings (``"twin"`` + ``model`` written before the groups)."""
    if forecast in (None, "twin"):
        return "learned" if model is None else model
    if model is not None and model != "learned" and model != forecast:
        raise ValueError(
            f"model={model!r} is not allowed with forecast={forecast!r}: the forecast names the twin itself "
            f"('learned' or 'oracle'); drop model= or set forecast={model!r}"
        )
    return forecast


def _scale(scale: Any, ema: float | None) -> float | AutoScale:
    """``lookahead_scale`` from a mapping: ``"auto"`` (with ``scale_ema``) or ``{"ema": ...}`` is an
    :class:`AutoScale`; ``scale_ema`` with a fixed scale is refused unless it is the default."""
    if scale == "auto" or isinstance(scale, (Mapping, AutoScale)):
        base = (
            AutoScale(**scale) if isinstance(scale, Mapping) else scale if isinstance(scale, AutoScale) else AutoScale()
        )
        return base if ema is None else AutoScale(ema)
    if isinstance(scale, str):
        raise ValueError(f"lookahead_scale={scale!r} is not allowed; use a finite nonzero number or 'auto'")
    if ema is not None and ema != AutoScale().ema:
        raise ValueError(f"scale_ema={ema!r} is not allowed with lookahead_scale={scale!r}: only 'auto' uses it")
    return scale


def _check_count(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name}={value!r} is not allowed; it must be an int >= 0")
