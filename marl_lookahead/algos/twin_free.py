"""The twin-free forecasts of the lookahead: pi~ from the last real step instead of a learned twin.

``forecast="last_step"`` (:class:`LastStep`): pi~ = pi^k + (pi^k - pi^{k-1}) in parameter space, the
last real step repeated. ``forecast="random_direction"`` (:class:`RandomDirection`): per agent i,

    pi~_i = pi^k_i + |Delta_i| z_i / |z_i|,    Delta_i = pi^k_i - pi^{k-1}_i,   z_i ~ N(0, I)

over the agent's actor parameters (every policy parameter that shapes the action distribution; the
SB3 value branch is left as it is), so that pi~ is one step of the last real step's size in a uniformly
random direction. Both are :class:`~marl_lookahead.algos.forecast.Forecast` kinds: no twin to build,
fit or roll out and no psi pass, so a lookahead iteration costs about a plain one; they remember the
policies of the last two real updates (``last_step.pt`` in checkpoints).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from marl_lookahead.algos.forecast import Clock, LookaheadForecast, Proposal, lerp_states
from marl_lookahead.algos.lookahead_config import LookaheadConfig
from marl_lookahead.algos.policies import Agent, clone_models
from marl_lookahead.algos.rollout import RolloutBatch
from marl_lookahead.algos.update import UpdateStats

LAST_STEP_FILE = "last_step.pt"
VALUE_PREFIXES = ("value_net.", "mlp_extractor.value_net.", "vf_features_extractor.")  # SB3's value branch
PolicyStates = dict[str, dict[str, th.Tensor]]  # {agent: policy state_dict}


class LastStep(LookaheadForecast):
    """``forecast="last_step"``: the policies after the last two real updates, pi^{k-1} and pi^k, so
    that pi~ = pi^k + (pi^k - pi^{k-1}) (the last real step repeated, in parameter space) needs no twin.

    :param config: the lookahead's settings (warm-up, scale, first agent).
    """

    def __init__(self, config: LookaheadConfig) -> None:
        super().__init__(config)
        self.previous: PolicyStates | None = None  # pi^{k-1}
        self.last: PolicyStates | None = None  # pi^k

    def has_data(self) -> bool:
        """Whether two real updates are recorded (the step pi^k - pi^{k-1} exists)."""
        return self.previous is not None

    def take_in(self, batch: RolloutBatch, pi_k1: Mapping[str, Agent]) -> dict[str, float]:
        """Record ``pi_k1`` (the policies right after a real update; ``batch`` is not needed)."""
        self.previous = self.last
        self.last = {agent: cloned_state(model) for agent, model in pi_k1.items()}
        return {}

    def lookahead_round(
        self, start: Mapping[str, Agent], order: Sequence[str] | None, clock: Clock, proposal: Proposal
    ) -> tuple[dict[str, Agent], UpdateStats | None]:
        return self.extrapolate(start), None

    @th.no_grad()
    def extrapolate(self, start: Mapping[str, Agent]) -> dict[str, Agent]:
        """Copies of ``start`` (pi^k) whose policy parameters are ``pi^k + (pi^k - pi^{k-1})``."""
        out = clone_models(start)
        for agent, model in out.items():
            model.policy.load_state_dict(lerp_states(self.previous[agent], start[agent].policy.state_dict(), 2.0))
        return out

    def memory_state(self) -> dict[str, Any]:
        return {"previous": self.previous, "last": self.last}

    def load_memory_state(self, state: dict[str, Any]) -> None:
        self.previous, self.last = state["previous"], state["last"]

    def write_memory(self, folder: Path) -> None:
        th.save(self.memory_state(), folder / LAST_STEP_FILE)

    def read_memory(self, folder: Path) -> None:
        self.load_memory_state(th.load(folder / LAST_STEP_FILE, weights_only=True))


class RandomDirection(LastStep):
    """``forecast="random_direction"``: pi~ = pi^k plus, per agent, a step of the norm of its last real
    step ``|pi^k - pi^{k-1}|`` (over its actor parameters, :func:`actor_keys`) in a uniformly random
    direction of those parameters (a standard Gaussian draw from this object's own RNG, normalized).

    :param config: the lookahead's settings (warm-up, scale, first agent).
    :param seed: seeds the directions' RNG (None: unseeded); its state is checkpointed with the policies.
    """

    def __init__(self, config: LookaheadConfig, seed: int | None) -> None:
        super().__init__(config)
        self.rng = np.random.default_rng(seed)

    @th.no_grad()
    def extrapolate(self, start: Mapping[str, Agent]) -> dict[str, Agent]:
        """Copies of ``start`` (pi^k) at ``pi^k + |Delta| z / |z|`` per agent (see the class)."""
        out = clone_models(start)
        for agent, model in out.items():
            end, begin = start[agent].policy.state_dict(), self.previous[agent]
            keys = actor_keys(start[agent])
            norm = math.sqrt(sum(float((end[k].double() - begin[k].double()).square().sum()) for k in keys))
            noise = {k: th.as_tensor(self.rng.standard_normal(tuple(end[k].shape))) for k in keys}
            scale = norm / math.sqrt(sum(float(z.square().sum()) for z in noise.values()))
            moved = {k: (end[k].double() + scale * noise[k]).to(end[k].dtype) if k in noise else end[k] for k in end}
            model.policy.load_state_dict(moved)
        return out

    def memory_state(self) -> dict[str, Any]:
        return {**super().memory_state(), "rng": self.rng.bit_generator.state}

    def load_memory_state(self, state: dict[str, Any]) -> None:
        super().load_memory_state(state)
        self.rng.bit_generator.state = state["rng"]


def actor_keys(model: Agent) -> list[str]:
    """The names of the agent's policy parameters that shape its action distribution: every parameter
    of its SB3 policy (each shared one once) but the value branch's (``VALUE_PREFIXES``)."""
    return [name for name, _ in model.policy.named_parameters() if not name.startswith(VALUE_PREFIXES)]


def cloned_state(model: Agent) -> dict[str, th.Tensor]:
    """A copy of ``model``'s policy state_dict (the live one changes in place with every update)."""
    return {key: value.detach().clone() for key, value in model.policy.state_dict().items()}
