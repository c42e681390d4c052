"""Centralized critic V(state): an MLP on the env's global state with its own optimizer."""

from __future__ import annotations

import copy
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import explained_variance
from torch import nn

from marl_lookahead.algos.mlp_grad import Mlp
from marl_lookahead.algos.policies import Agent
from marl_lookahead.algos.utils import EpochShuffles, check_positive

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}  # also the presets' activation_fn


class ValueNorm(nn.Module):
    """Running mean and variance of the value targets (exact over all targets seen so far).

    The critic regresses normalized targets ``(v - mean) / std``; ``std`` is at least ``min_std``.
    """

    def __init__(self, min_std: float = 0.1) -> None:
        super().__init__()
        self.min_std = min_std
        self.register_buffer("mean", th.zeros((), dtype=th.float64))
        self.register_buffer("var", th.ones((), dtype=th.float64))
        self.register_buffer("count", th.zeros((), dtype=th.float64))

    def update(self, x: th.Tensor) -> None:
        """Fold a batch of targets ``x`` (any shape) into the statistics (parallel Welford)."""
        x = x.detach().to(th.float64).flatten()
        n, mean, var = x.numel(), x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta**2 * self.count * n / total
        self.mean.copy_(self.mean + delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    @property
    def std(self) -> th.Tensor:
        return self.var.sqrt().clamp(min=self.min_std)

    def normalize(self, x: th.Tensor) -> th.Tensor:
        return ((x - self.mean) / self.std).to(x.dtype)

    def denormalize(self, x: th.Tensor) -> th.Tensor:
        return (x * self.std + self.mean).to(x.dtype)


class CentralCritic(nn.Module):
    """V(s) on the global state, trained on value targets by minibatch Adam (its gradients written by
    hand, :mod:`~marl_lookahead.algos.mlp_grad`).

    :param state_dim: size of the flat global state.
    :param net_arch: hidden layer sizes.
    :param activation: ``"tanh"`` or ``"relu"``.
    :param learning_rate: Adam step size (constant).
    :param n_epochs: passes over the batch per update (the :class:`Trainer` defaults it to the agents').
    :param batch_size: minibatch size (the last minibatch of an epoch may be smaller; the
        :class:`Trainer` defaults it to the agents' ``batch_size``).
    :param max_grad_norm: gradient-norm clip per step.
    :param value_norm: regress targets normalized by their running mean and std.
    :param clip_range_vf: if set, clipped value loss: the prediction may move at most this far (in
        normalized units) from the pre-update prediction, PPO style (max of clipped and unclipped loss).
    :param huber_delta: if set, Huber loss with this delta; else squared error ``0.5 x^2``.
    :param adam_eps: Adam epsilon (the optimizer is ``torch.optim.Adam`` in its fused form).
    """

    def __init__(
        self,
        state_dim: int,
        net_arch: tuple[int, ...] | list[int] = (64, 64),
        activation: str = "tanh",
        learning_rate: float = 3e-4,
        n_epochs: int = 10,
        batch_size: int = 64,
        max_grad_norm: float = 0.5,
        value_norm: bool = True,
        clip_range_vf: float | None = None,
        huber_delta: float | None = None,
        adam_eps: float = 1e-5,
        device: str | th.device = "cpu",
    ) -> None:
        super().__init__()
        check_positive("state_dim", state_dim, integer=True)
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation={activation!r} is not allowed; use one of {sorted(ACTIVATIONS)}")
        for size in net_arch:
            check_positive("net_arch entry", size, integer=True)
        for name, value in (
            ("learning_rate", learning_rate),
            ("max_grad_norm", max_grad_norm),
            ("adam_eps", adam_eps),
        ):
            check_positive(name, value)
        check_positive("n_epochs", n_epochs, integer=True)
        check_positive("batch_size", batch_size, integer=True)
        for name, value in (("clip_range_vf", clip_range_vf), ("huber_delta", huber_delta)):
            if value is not None:
                check_positive(name, value)
        self.config: dict[str, Any] = dict(
            state_dim=int(state_dim),
            net_arch=list(net_arch),
            activation=activation,
            learning_rate=learning_rate,
            n_epochs=n_epochs,
            batch_size=batch_size,
            max_grad_norm=max_grad_norm,
            value_norm=value_norm,
            clip_range_vf=clip_range_vf,
            huber_delta=huber_delta,
            adam_eps=adam_eps,
        )
        layers: list[nn.Module] = []
        sizes = [int(state_dim), *net_arch]
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            layers += [_orthogonal(nn.Linear(fan_in, fan_out), np.sqrt(2)), ACTIVATIONS[activation]()]
        layers.append(_orthogonal(nn.Linear(sizes[-1], 1), 1.0))
        self.net = nn.Sequential(*layers)
        self.value_norm = ValueNorm() if value_norm else None
        self.to(device)
        self.optimizer = th.optim.Adam(self.net.parameters(), lr=learning_rate, eps=adam_eps, fused=True)

    @property
    def device(self) -> th.device:
        return next(self.net.parameters()).device

    def forward(self, states: th.Tensor) -> th.Tensor:
        """Normalized value, ``(B, state_dim) -> (B,)``."""
        return self.net(states).squeeze(-1)

    @th.no_grad()
    def predict(self, states: np.ndarray) -> np.ndarray:
        """Denormalized V(s), ``(..., state_dim) -> (...)`` float64."""
        x = th.as_tensor(states, dtype=th.float32, device=self.device)
        v = self(x.reshape(-1, x.shape[-1]))
        if self.value_norm is not None:
            v = self.value_norm.denormalize(v)
        return v.double().cpu().numpy().reshape(x.shape[:-1])

    def fit(
        self,
        states: np.ndarray,
        targets: np.ndarray,
        rng: np.random.Generator | EpochShuffles,
        values: np.ndarray | None = None,
    ) -> dict[str, float]:
        """Regress V(states) on ``targets`` for ``n_epochs``; ``states (N, S)``, ``targets (N,)``.

        :param rng: draws each epoch's row order; an :class:`EpochShuffles` shares the orders that the
            actors of the same update drew (or draws them first).
        :param values: ``(N,)`` this critic's current :meth:`predict` of ``states``, when the caller
            has it (the update computed it for the advantages): saves one forward pass; None: computed.
        :return: ``{"loss", "explained_variance"}`` (the latter of the pre-update prediction).
        """
        cfg = self.config
        x = th.as_tensor(states, dtype=th.float32, device=self.device)
        y = th.as_tensor(targets, dtype=th.float32, device=self.device)
        with th.no_grad():
            if values is None:
                old = self(x)
                old_values = old if self.value_norm is None else self.value_norm.denormalize(old)
            else:  # predict's float64 of float32 values: the float32 cast is exact
                old_values = old = th.as_tensor(values, dtype=th.float32, device=self.device)
            if self.value_norm is not None:
                self.value_norm.update(y)
                old = self.value_norm.normalize(old_values)  # in the updated statistics' units
                y = self.value_norm.normalize(y)
        shuffles = rng if isinstance(rng, EpochShuffles) else EpochShuffles(rng)
        parameters, batch_size = list(self.net.parameters()), cfg["batch_size"]
        mlp = Mlp.of(list(self.net))  # the net's backward by hand (mlp_grad.py)
        total, steps = th.zeros((), device=self.device), 0  # the loss summed over minibatches, on the device
        for epoch in range(cfg["n_epochs"]):
            order = shuffles.order(len(y), epoch, self.device)
            xs, ys, olds = x[order], y[order], old[order]  # one gather per epoch; minibatches are views
            for start in range(0, len(y), batch_size):
                rows = slice(start, start + batch_size)
                loss = self._loss_and_grads(mlp, xs[rows], ys[rows], olds[rows])
                nn.utils.clip_grad_norm_(parameters, cfg["max_grad_norm"])
                self.optimizer.step()
                total += loss
                steps += 1
        ev = explained_variance(old_values.cpu().numpy(), np.asarray(targets, dtype=np.float32))
        return {"loss": float(total / steps), "explained_variance": float(ev)}

    @th.no_grad()
    def _loss_and_grads(self, mlp: Mlp, x: th.Tensor, y: th.Tensor, old: th.Tensor) -> th.Tensor:
        """The minibatch loss ``mean_n l_n`` (a scalar) of normalized predictions on ``x`` ``(N, S)``
        against ``y`` ``(N,)``, with its gradient written into the net's ``.grad``. Per row, with e the
        error: l = e^2 / 2 (dl/de = e) or Huber (dl/de = clip(e, -delta, delta)); with ``clip_range_vf``,
        l = max(l(pred), l(clipped)) where clipped = old + clip(pred - old, -eps, eps), whose gradient
        is the larger term's (the clipped one's is 0 outside the range)."""
        cfg = self.config
        pred, inputs = mlp.forward(x)
        pred = pred.squeeze(-1)
        error = pred - y
        loss, grad = self._loss(error), self._loss_grad(error)
        if cfg["clip_range_vf"] is not None:
            eps = cfg["clip_range_vf"]
            clipped = old + (pred - old).clamp(-eps, eps)
            loss_clipped = self._loss(clipped - y)
            inside = (pred - old).abs() <= eps
            larger = loss_clipped > loss
            grad = th.where(larger, self._loss_grad(clipped - y) * inside, grad)
            loss = th.maximum(loss, loss_clipped)
        mlp.backward(inputs, (grad / len(y))[:, None])
        return loss.mean()

    def _loss(self, error: th.Tensor) -> th.Tensor:
        delta = self.config["huber_delta"]
        if delta is None:
            return 0.5 * error**2
        return nn.functional.huber_loss(error, th.zeros_like(error), reduction="none", delta=delta)

    def _loss_grad(self, error: th.Tensor) -> th.Tensor:
        """d loss / d error of :meth:`_loss`."""
        delta = self.config["huber_delta"]
        return error if delta is None else error.clamp(-delta, delta)

    def checkpoint(self) -> dict[str, Any]:
        """A copy of all that restores this critic exactly: config, weights, value norm, optimizer."""
        return copy.deepcopy(
            {"config": self.config, "state_dict": self.state_dict(), "optimizer": self.optimizer.state_dict()}
        )

    def restore(self, checkpoint: dict[str, Any]) -> None:
        """Load a :meth:`checkpoint` of a critic with the same shape and config."""
        if checkpoint["config"] != self.config:
            raise ValueError(f"critic checkpoint config {checkpoint['config']} differs from {self.config}")
        self.load_state_dict(checkpoint["state_dict"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])


def _orthogonal(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


CRITIC_FOLLOWS_AGENTS = ("n_epochs", "batch_size")  # CentralCritic fields defaulted to the agents'


def critic_defaults_from_agents(models: Mapping[str, Agent], critic_kwargs: Mapping[str, Any]) -> dict[str, int]:
    """The :class:`CentralCritic` ``n_epochs`` / ``batch_size`` that ``critic_kwargs`` leaves out, taken
    from the agents (their common value; when they differ, the first agent's, with a warning)."""
    chosen = {}
    for name in CRITIC_FOLLOWS_AGENTS:
        if name in critic_kwargs:
            continue
        values = {agent: int(getattr(model, name)) for agent, model in models.items()}
        first, value = next(iter(values.items()))
        if len(set(values.values())) > 1:
            warnings.warn(
                f"the agents' {name} differ ({values}); the centralized critic uses {first}'s {name}={value} "
                f"(pass critic_kwargs={{{name!r}: ...}} to choose)",
                stacklevel=4,
            )
        chosen[name] = value
    return chosen
