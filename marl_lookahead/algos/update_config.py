"""The settings of the update operator psi shared by all agents: :class:`UpdateConfig`, whose
:class:`OffPolicyConfig` part (V-trace, the behaviour weight, the trust region's centre, HAPPO's factor
clip) acts only when the behaviour mu differs from the start pi^k."""

from __future__ import annotations

from dataclasses import dataclass

from marl_lookahead.algos.returns import ADVANTAGE_MODES
from marl_lookahead.algos.utils import check_fraction, check_positive

ALGOS = ("ippo", "mappo", "happo")
CLIP_AROUND = ("start", "behaviour")


@dataclass(frozen=True, kw_only=True)
class OffPolicyConfig:
    """The settings of psi that act only when the behaviour mu differs from the start pi^k (a lookahead
    iteration's real update): V-trace's truncations, the advantage form, the behaviour weight's clip, the
    trust region's centre and HAPPO's factor clip. :class:`UpdateConfig` has them as its own fields;
    ``LookaheadConfig.real_update`` holds the lookahead's.

    :param rho_bar: V-trace truncation of the joint ratio in the TD term.
    :param c_bar: V-trace truncation of the joint ratio in the trace.
    :param advantage: ``"action"`` (the advantage of the sampled joint action, no importance weight at
        its own step: J(pi, mu)'s A_{pi^k}(s, a)) or ``"lambda"`` (v_t - V(s_t)); see ``returns.vtrace``.
        Both are GAE when mu = start.
    :param is_clip: upper bound of the behaviour weight w_i; None (default) keeps the exact ratio of
        J(pi, mu).
    :param clip_around: trust region around the start policy (``"start"``) or the behaviour (``"behaviour"``).
    :param factor_clip: if set, HAPPO's factor M is clipped to ``[1 / factor_clip, factor_clip]``.
    """

    rho_bar: float = 1.0
    c_bar: float = 1.0
    advantage: str = "action"
    is_clip: float | None = None
    clip_around: str = "start"
    factor_clip: float | None = None

    def __post_init__(self) -> None:
        for name, allowed in (("advantage", ADVANTAGE_MODES), ("clip_around", CLIP_AROUND)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is not allowed; use one of {allowed}")
        check_positive("rho_bar", self.rho_bar)
        check_positive("c_bar", self.c_bar)
        if self.is_clip is not None:
            check_positive("is_clip", self.is_clip)
        if self.factor_clip is not None and not (isinstance(self.factor_clip, (int, float)) and self.factor_clip > 1):
            raise ValueError(f"factor_clip={self.factor_clip!r} is not allowed; use None or a number > 1")


@dataclass(frozen=True)
class UpdateConfig(OffPolicyConfig):
    """Settings of psi shared by all agents (per-agent PPO hyperparameters live on the models), with the
    keyword-only fields of :class:`OffPolicyConfig` (``rho_bar``, ``c_bar``, ``advantage``, ``is_clip``,
    ``clip_around``, ``factor_clip``).

    :param algo: ``"ippo"``, ``"mappo"`` or ``"happo"``.
    :param gamma: discount.
    :param gae_lambda: lambda of GAE / V-trace.
    :param fixed_order: HAPPO updates agents in ``possible_agents`` order instead of a fresh random one.
    :param mean_bound_coef: weight c_b >= 0 of the penalty ``c_b * 0.5 mean_n sum_d e_d^2`` added to each
        Box-action agent's loss, e the distance of its Gaussian mean outside the action bounds
        (:mod:`~marl_lookahead.algos.action_bounds`; zero inside the box); 0 (default): no penalty.
    :param stack_agents: MAPPO trains each group of agents whose Gaussian MLP policies have the same
        shapes and hyperparameters as one stacked network (one batched matmul per layer,
        :mod:`~marl_lookahead.algos.stacked_update`; the same update up to float rounding); False: one
        agent after another. HAPPO and IPPO always train one agent at a time.
    """

    algo: str = "mappo"
    gamma: float = 0.99
    gae_lambda: float = 0.95
    fixed_order: bool = False
    mean_bound_coef: float = 0.0
    stack_agents: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.algo not in ALGOS:
            raise ValueError(f"algo={self.algo!r} is not allowed; use one of {ALGOS}")
        check_fraction("gamma", self.gamma)
        check_fraction("gae_lambda", self.gae_lambda)
        if not isinstance(self.stack_agents, bool):
            raise ValueError(f"stack_agents={self.stack_agents!r} is not allowed; use True or False")
        coef = self.mean_bound_coef
        if isinstance(coef, bool) or not isinstance(coef, (int, float)) or not (0 <= coef < float("inf")):
            raise ValueError(f"mean_bound_coef={coef!r} is not allowed; use a finite number >= 0 (0: no penalty)")
