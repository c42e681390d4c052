"""Building blocks of the learned models: ensemble layers, Gaussian and two-hot heads, normalizers,
the NLL.

An ensemble of ``E`` MLPs is evaluated in one batched matrix product per layer: weights have shape
``(E, in, out)`` and inputs ``(E, B, in)``. Every parameter has the member axis first, so per-member
snapshots (early stopping) are plain indexing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch as th
from torch import nn
from torch.nn import functional as F


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps: ``(E, B, in) -> (E, B, out)``."""

    def __init__(self, members: int, in_features: int, out_features: int, generator: th.Generator) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(_uniform((members, in_features, out_features), bound, generator))
        self.bias = nn.Parameter(_uniform((members, 1, out_features), bound, generator))

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        if members is None:
            return th.baddbmm(self.bias, x, self.weight)
        return th.baddbmm(self.bias[members], x, self.weight[members])


class EnsembleMLP(nn.Module):
    """``E`` MLPs with SiLU activations: ``(E', B, in) -> (E', B, out)`` for all members or a subset."""

    def __init__(self, members: int, in_dim: int, out_dim: int, hidden: Sequence[int], generator: th.Generator) -> None:
        super().__init__()
        sizes = [in_dim, *hidden, out_dim]
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b, generator) for a, b in zip(sizes[:-1], sizes[1:]))

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        for layer in self.layers[:-1]:
            x = F.silu(layer(x, members))
        return self.layers[-1](x, members)


class GaussianEnsemble(nn.Module):
    """``E`` MLPs mapping ``(E, B, in)`` to a diagonal Gaussian over ``out_dim`` dims.

    The log-variance is squashed softly into ``[min_logvar, max_logvar]``, two learned per-member,
    per-dimension bounds (initialised to -10 and 0.5); :meth:`bound_penalty` is the regularizer that
    keeps them tight.
    """

    def __init__(self, members: int, in_dim: int, out_dim: int, hidden: Sequence[int], generator: th.Generator) -> None:
        super().__init__()
        self.mlp = EnsembleMLP(members, in_dim, 2 * out_dim, hidden, generator)
        self.max_logvar = nn.Parameter(th.full((members, 1, out_dim), 0.5))
        self.min_logvar = nn.Parameter(th.full((members, 1, out_dim), -10.0))

    @property
    def members(self) -> int:
        return self.max_logvar.shape[0]

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """``x`` (E', B, in) for all members or the ``members`` subset -> mean, logvar (E', B, out)."""
        mean, raw = self.mlp(x, members).chunk(2, dim=-1)
        low = self.min_logvar if members is None else self.min_logvar[members]
        high = self.max_logvar if members is None else self.max_logvar[members]
        logvar = high - F.softplus(high - raw)
        return mean, low + F.softplus(logvar - low)

    def bound_penalty(self) -> th.Tensor:
        """Per-member ``sum(max_logvar) - sum(min_logvar)``: (E,)."""
        return (self.max_logvar - self.min_logvar).sum(dim=(1, 2))


class TwoHotEnsemble(nn.Module):
    """``E`` MLP classifiers of a scalar reward over ``bins`` fixed bins, two-hot encoded in symlog space.

    The recipe of DreamerV3 (Hafner et al., 2023): 255 bins evenly spaced over ``[-20, 20]`` in
    ``symlog(r) = sign(r) log(1 + |r|)``; a target ``r`` puts weight on the two bins around
    ``symlog(r)``, linearly interpolated; the loss is the cross-entropy against that two-hot vector;
    the prediction is ``symexp(sum_k p_k b_k)``. The output layer starts at zero, so an unfitted head
    predicts exactly 0. No normalization statistics are involved: the fixed bins serve every reward
    scale (rewards beyond ``+-symexp(20)`` are clipped to the outer bins) and stay valid across
    incremental refits.
    """

    def __init__(
        self, members: int, in_dim: int, hidden: Sequence[int], generator: th.Generator, bins: int = 255
    ) -> None:
        super().__init__()
        self.mlp = EnsembleMLP(members, in_dim, bins, hidden, generator)
        with th.no_grad():
            self.mlp.layers[-1].weight.zero_()
            self.mlp.layers[-1].bias.zero_()
        self.register_buffer("bins", th.linspace(-20.0, 20.0, bins), persistent=False)

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """``x`` (E', B, in) for all members or the ``members`` subset -> logits (E', B, bins)."""
        return self.mlp(x, members)

    def two_hot(self, rewards: th.Tensor) -> th.Tensor:
        """Rewards (B,) -> two-hot targets (B, bins) whose bin-weighted mean is ``symlog(r)``."""
        y = symlog(rewards.to(th.float32)).clamp(float(self.bins[0]), float(self.bins[-1]))
        upper = th.searchsorted(self.bins, y).clamp(1, len(self.bins) - 1)
        low, high = self.bins[upper - 1], self.bins[upper]
        weight = ((y - low) / (high - low))[:, None]
        target = th.zeros(len(y), len(self.bins))
        target.scatter_(1, (upper - 1)[:, None], 1.0 - weight)
        target.scatter_add_(1, upper[:, None], weight)
        return target

    def cross_entropy(self, logits: th.Tensor, target: th.Tensor) -> th.Tensor:
        """Per-member mean cross-entropy of logits (E, B, bins) against targets (B or E x B, bins): (E,)."""
        return -(target * F.log_softmax(logits, dim=-1)).sum(-1).mean(-1)

    def expected(self, logits: th.Tensor) -> th.Tensor:
        """Logits (..., bins) -> predicted rewards (...): ``symexp`` of the expected bin."""
        return symexp((F.softmax(logits, dim=-1) * self.bins).sum(-1))


def symlog(x: th.Tensor) -> th.Tensor:
    """``sign(x) log(1 + |x|)``, elementwise."""
    return th.sign(x) * th.log1p(x.abs())


def symexp(x: th.Tensor) -> th.Tensor:
    """The inverse of :func:`symlog`: ``sign(x) (exp(|x|) - 1)``, elementwise."""
    return th.sign(x) * th.expm1(x.abs())


def gaussian_nll(
    mean: th.Tensor,
    logvar: th.Tensor,
    target: th.Tensor,
    mask: th.Tensor | None = None,
    beta: float = 0.0,
) -> th.Tensor:
    """Per-member Gaussian negative log-likelihood (constant dropped): sum over dims, mean over the batch.

    ``mean``, ``logvar`` (E, B, D); ``target`` broadcastable to them; ``mask`` (..., D) of 0/1 selects dims.
    Returns (E,). With ``beta = 0`` this is ``1/2 [(y - mu)^T Sigma^-1 (y - mu) + log |Sigma|]`` for a
    diagonal Sigma (paper eq. 16-17). ``beta > 0`` weights each term by ``sigma^(2 beta)``, held constant
    in the gradient (the "beta-NLL" of Seitzer et al., 2022): the minimizers stay those of the NLL, but
    dims the model can predict almost exactly no longer swamp the gradient of the others.
    """
    per_dim = 0.5 * ((target - mean) ** 2 * th.exp(-logvar) + logvar)
    if beta:
        per_dim = per_dim * th.exp(beta * logvar.detach())
    if mask is not None:
        per_dim = per_dim * mask
    return per_dim.sum(-1).mean(-1)


class Normalizer(nn.Module):
    """Affine standardisation ``(x - mean) / std`` with statistics fitted on data.

    Features whose std is below 1e-6 get ``std = constant_scale`` instead: 1 for inputs (a constant
    input that later varies is not blown up), something tiny for targets (a constant target is
    reproduced exactly by :meth:`inverse`).
    """

    def __init__(self, shape: Sequence[int], constant_scale: float = 1.0) -> None:
        super().__init__()
        self.constant_scale = constant_scale
        self.register_buffer("mean", th.zeros(*shape))
        self.register_buffer("std", th.ones(*shape))

    def fit(self, data: th.Tensor, dims: int | tuple[int, ...] = 0) -> None:
        self.mean.copy_(data.mean(dims, keepdim=True).reshape(self.mean.shape))
        std = data.std(dims, unbiased=False, keepdim=True).reshape(self.std.shape)
        self.std.copy_(th.where(std < 1e-6, th.full_like(std, self.constant_scale), std))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, z: th.Tensor) -> th.Tensor:
        return z * self.std + self.mean


def _uniform(shape: tuple[int, ...], bound: float, generator: th.Generator) -> th.Tensor:
    return (th.rand(shape, generator=generator) * 2.0 - 1.0) * bound
