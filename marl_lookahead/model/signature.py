"""The part of an env's interface that a buffer or a learned model is tied to.

An :class:`EnvSignature` lists the agents, the global-state size, the per-agent observation sizes and
the per-agent action spaces. Buffers and dynamics ensembles carry one, so that data or weights made for
one env are never silently used with another, and it turns per-agent action dicts into the flat
model input (Box actions clipped to their bounds, Discrete actions one-hot).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch as th
from gymnasium import spaces


@dataclass(frozen=True)
class ActionSpec:
    """One agent's action space: ``kind`` "box" (``dim`` floats in [low, high]) or "discrete"
    (``dim`` choices ``start .. start + dim - 1``)."""

    kind: str
    dim: int
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()
    start: int = 0

    @classmethod
    def from_space(cls, agent: str, space: spaces.Space) -> ActionSpec:
        if isinstance(space, spaces.Box) and len(space.shape) == 1:
            return cls("box", int(space.shape[0]), tuple(map(float, space.low)), tuple(map(float, space.high)))
        if isinstance(space, spaces.Discrete):
            return cls("discrete", int(space.n), start=int(space.start))
        raise ValueError(f"action space of {agent!r} is {space}; the model twin supports 1-D Box and Discrete actions")


@dataclass(frozen=True)
class EnvSignature:
    """Agents, state size, observation sizes and action specs of an env (all in agent order)."""

    agents: tuple[str, ...]
    state_dim: int
    obs_dims: tuple[int, ...]
    actions: tuple[ActionSpec, ...]

    @classmethod
    def from_env(cls, env: Any) -> EnvSignature:
        """Read the signature of a PettingZoo ``ParallelEnv`` that has a 1-D Box ``state_space``."""
        state_space = getattr(env, "state_space", None)
        if not isinstance(state_space, spaces.Box) or len(state_space.shape) != 1:
            raise ValueError(f"the model twin needs an env with a 1-D Box state_space and state(), got {state_space!r}")
        agents = tuple(env.possible_agents)
        obs_dims = []
        for agent in agents:
            space = env.observation_space(agent)
            if not isinstance(space, spaces.Box) or len(space.shape) != 1:
                raise ValueError(f"observation space of {agent!r} is {space}; the model twin needs 1-D Box obs")
            obs_dims.append(int(space.shape[0]))
        actions = tuple(ActionSpec.from_space(agent, env.action_space(agent)) for agent in agents)
        return cls(agents, int(state_space.shape[0]), tuple(obs_dims), actions)

    @property
    def action_input_dim(self) -> int:
        """Width of the flat model input of a joint action (Box: dim, Discrete: one-hot of n)."""
        return sum(spec.dim for spec in self.actions)

    def to_dict(self) -> dict[str, Any]:
        """Plain python containers (loadable by ``torch.load(weights_only=True)`` and JSON)."""
        return {
            "agents": list(self.agents),
            "state_dim": self.state_dim,
            "obs_dims": list(self.obs_dims),
            "actions": [asdict(spec) for spec in self.actions],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EnvSignature:
        actions = tuple(
            ActionSpec(a["kind"], int(a["dim"]), tuple(a["low"]), tuple(a["high"]), int(a["start"]))
            for a in data["actions"]
        )
        return cls(tuple(data["agents"]), int(data["state_dim"]), tuple(map(int, data["obs_dims"])), actions)

    def require_same(self, other: EnvSignature, what: str, against: str) -> None:
        """Raise ``ValueError`` naming the first difference between ``other`` (``what``) and self."""
        for field in ("agents", "state_dim", "obs_dims", "actions"):
            mine, theirs = getattr(self, field), getattr(other, field)
            if mine != theirs:
                raise ValueError(
                    f"{what} does not match {against}: {field} is {theirs} there but {mine} here "
                    f"(was it made for another env?)"
                )

    def check_actions(self, actions: Any, batch: int) -> dict[str, th.Tensor]:
        """Validate a batch of joint actions ``{agent: (batch, dim)}`` (Discrete: ``(batch,)`` ints).

        Accepts numpy arrays or torch tensors; returns torch tensors (float32 for Box, int64 for
        Discrete). Raises ``ValueError`` naming the agent, the shape or value and what is allowed.
        """
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict {{agent: array}}, got {type(actions).__name__}")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.agents]
        if missing or unknown:
            raise ValueError(
                f"actions need one entry per agent {list(self.agents)}; missing {missing}, unknown {unknown}"
            )
        return {agent: _check_one(agent, actions[agent], spec, batch) for agent, spec in zip(self.agents, self.actions)}

    def encode_actions(self, actions: Any, batch: int) -> th.Tensor:
        """Check a batch of joint actions (see :meth:`check_actions`) and flatten it into the model
        input: ``(batch, action_input_dim)`` float32, Box clipped to its bounds, Discrete one-hot."""
        parts = []
        checked = self.check_actions(actions, batch)
        for agent, spec in zip(self.agents, self.actions):
            value = checked[agent]
            if spec.kind == "box":
                low, high = th.tensor(spec.low), th.tensor(spec.high)
                parts.append(th.clamp(value, low.to(th.float32), high.to(th.float32)))
            else:
                parts.append(th.nn.functional.one_hot(value - spec.start, spec.dim).to(th.float32))
        return th.cat(parts, dim=1)


def _check_one(agent: str, value: Any, spec: ActionSpec, batch: int) -> th.Tensor:
    tensor = th.as_tensor(value)
    if spec.kind == "box":
        if tuple(tensor.shape) != (batch, spec.dim):
            raise ValueError(f"actions[{agent!r}] must have shape ({batch}, {spec.dim}), got {tuple(tensor.shape)}")
        if not (tensor.is_floating_point() or tensor.dtype in _INTEGER_DTYPES):
            raise ValueError(f"actions[{agent!r}] must be numeric, got dtype {tensor.dtype}")
        tensor = tensor.to(th.float32)
        if not bool(th.isfinite(tensor).all()):
            raise ValueError(f"actions[{agent!r}] contains NaN or inf")
        return tensor
    if tensor.dim() == 2 and tensor.shape[1] == 1:
        tensor = tensor[:, 0]
    if tuple(tensor.shape) != (batch,):
        raise ValueError(f"actions[{agent!r}] (Discrete) must have shape ({batch},), got {tuple(tensor.shape)}")
    if tensor.is_floating_point():
        if not bool((tensor == th.round(tensor)).all()):
            raise ValueError(f"actions[{agent!r}] (Discrete) must hold integers, got {tensor.tolist()[:8]}")
    elif tensor.dtype not in _INTEGER_DTYPES:
        raise ValueError(f"actions[{agent!r}] (Discrete) must hold integers, got dtype {tensor.dtype}")
    tensor = tensor.to(th.int64)
    low, high = spec.start, spec.start + spec.dim
    bad = (tensor < low) | (tensor >= high)
    if bool(bad.any()):
        raise ValueError(f"actions[{agent!r}] must be integers in [{low}, {high}), got {tensor[bad].tolist()[:8]}")
    return tensor


_INTEGER_DTYPES = (th.int8, th.int16, th.int32, th.int64, th.uint8, th.bool)


def env_method(env: Any, name: str) -> Any:
    """``env.<name>`` (or ``env.unwrapped.<name>``) when it is callable, else None: how the twin finds
    the optional ``obs_indices`` / ``is_terminal`` of an env without checking its class."""
    for candidate in (env, getattr(env, "unwrapped", env)):
        method = getattr(candidate, name, None)
        if callable(method):
            return method
    return None
