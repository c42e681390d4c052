"""Fitting ensembles with a holdout split, early stopping and per-member best snapshots, and saving
a fitted model as one dict of tensors and plain values (``torch.load(weights_only=True)`` reads it)."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch as th
from torch import nn

from marl_lookahead.model.signature import EnvSignature
from marl_lookahead.validation import check_positive


@dataclass
class TrainResult:
    """What one call of :func:`train_members` did.

    ``holdout_loss[0]`` is measured before the first gradient step, then one entry per epoch (mean over
    members); ``best_holdout`` (E,) is each member's best holdout loss, whose weights were kept.
    """

    epochs: int
    steps: int
    train_loss: list[float]
    holdout_loss: list[float]
    best_holdout: th.Tensor
    stopped_early: bool


def split_indices(n: int, holdout: float, max_holdout: int, generator: th.Generator) -> tuple[th.Tensor, th.Tensor]:
    """Random disjoint (train, holdout) index tensors over ``range(n)``; the holdout has
    ``clip(round(holdout * n), 1, max_holdout)`` rows and the train part at least one."""
    if not 0.0 < holdout < 1.0:
        raise ValueError(f"holdout must be a fraction in (0, 1), got {holdout!r}")
    if n < 2:
        raise ValueError(f"fitting needs at least 2 transitions in the buffer, it has {n}")
    n_hold = min(max(1, round(holdout * n)), max_holdout, n - 1)
    order = th.randperm(n, generator=generator)
    return order[n_hold:], order[:n_hold]


def train_members(
    params: list[nn.Parameter],
    optimizer: th.optim.Optimizer,
    loss_fn: Callable[[th.Tensor], th.Tensor],
    holdout_fn: Callable[[], th.Tensor],
    n_train: int,
    batch_size: int,
    max_epochs: int | None,
    max_steps: int | None,
    patience: int,
    generator: th.Generator,
    min_improvement: float = 0.01,
) -> TrainResult:
    """Minibatch training of ``E`` members at once, each on its own shuffle of the training rows.

    ``loss_fn(idx)`` takes row indices (E, b) and returns the per-member loss (E,); ``holdout_fn()``
    returns the per-member holdout loss (E,). After every epoch a member whose holdout loss beat its
    best so far is snapshotted; training stops once no member improved by more than
    ``min_improvement`` (relative) for more than ``patience`` epochs, or at ``max_epochs`` /
    ``max_steps``. Every member ends with its best snapshot (possibly its starting weights).
    All ``params`` must have the member axis first.
    """
    if max_epochs is not None and max_epochs < 0 or max_steps is not None and max_steps < 0:
        raise ValueError(f"max_epochs and max_steps must be >= 0 or None, got {max_epochs}, {max_steps}")
    check_positive("batch_size", batch_size, integer=True)
    members = params[0].shape[0]
    with th.no_grad():
        best = holdout_fn()
    snapshot = [p.detach().clone() for p in params]
    result = TrainResult(0, 0, [], [float(best.mean())], best, False)
    stale = 0
    while (max_epochs is None or result.epochs < max_epochs) and (max_steps is None or result.steps < max_steps):
        order = th.argsort(th.rand(members, n_train, generator=generator), dim=1)
        losses = []
        for start in range(0, n_train, batch_size):
            if max_steps is not None and result.steps >= max_steps:
                break
            loss = loss_fn(order[:, start : start + batch_size])
            optimizer.zero_grad(set_to_none=True)
            loss.sum().backward()
            optimizer.step()
            losses.append(float(loss.detach().mean()))
            result.steps += 1
        result.epochs += 1
        result.train_loss.append(sum(losses) / max(1, len(losses)))
        with th.no_grad():
            current = holdout_fn()
            improved = current < best
            for param, kept in zip(params, snapshot):
                kept[improved] = param.detach()[improved]
            gain = (best - current) / best.abs().clamp_min(1e-8)
            best = th.minimum(best, current)
        result.holdout_loss.append(float(current.mean()))
        stale = 0 if bool((gain > min_improvement).any()) else stale + 1
        if stale > patience:
            result.stopped_early = True
            break
    with th.no_grad():
        for param, kept in zip(params, snapshot):
            param.copy_(kept)
    result.best_holdout = best
    return result


class Trainable:
    """A model ``net`` (an ``nn.Module``) with its optimizer and RNG, saved as one dict.

    Subclasses set ``signature``, ``config`` (their constructor arguments as plain values, the
    signature as a dict), ``net``, ``optimizer`` and ``generator``, and give ``net`` a boolean buffer
    ``fitted``.
    """

    signature: EnvSignature
    config: dict[str, Any]
    net: nn.Module
    optimizer: th.optim.Optimizer
    generator: th.Generator

    @property
    def is_fitted(self) -> bool:
        return bool(self.net.fitted)

    def require_fitted(self) -> None:
        if not self.is_fitted:
            raise RuntimeError(f"this {type(self).__name__} is not fitted yet; call fit(buffer) first")

    def state_dict(self) -> dict[str, Any]:
        """Config, weights, normalizers, optimizer state and RNG state (tensors and plain values only)."""
        return {
            "config": self.config,
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` of a model built with the same config."""
        if state["config"] != self.config:
            raise ValueError(f"state was saved with config {state['config']}, this model has {self.config}")
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Trainable:
        config = dict(state["config"])
        model = cls(EnvSignature.from_dict(config.pop("signature")), **config)
        model.load_state_dict(state)
        return model

    def save(self, path: str | os.PathLike) -> None:
        th.save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Trainable:
        return cls.from_state_dict(th.load(path, weights_only=True))
