"""The projection network h_phi(s, i) of paper eq. 18-19: agent i's observation from the global state.

Used by the model twin for envs whose local observations are not plain gathers of the state (no
``obs_indices``). One shared MLP takes the normalized state and a one-hot agent id and outputs a
diagonal Gaussian over the (normalized) observation, padded to the widest agent; padded dims are masked
out of the loss. Loss: ``sum_i -log N(o_i | mu_o(s, i), Sigma_o(s, i))`` averaged over states.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch as th
from torch import nn
from torch.nn import functional as F

from marl_lookahead.model.buffer import ReplayBuffer
from marl_lookahead.model.layers import GaussianEnsemble, Normalizer, gaussian_nll
from marl_lookahead.model.signature import EnvSignature
from marl_lookahead.model.training import Trainable, split_indices, train_members


@dataclass
class ProjectionReport:
    """Result of :meth:`ProjectionNet.fit`: the holdout MSE is over the valid normalized obs dims."""

    epochs: int
    steps: int
    train_loss: list[float]
    holdout_loss: list[float]
    holdout_mse: float


class _ProjectionModule(nn.Module):
    def __init__(self, signature: EnvSignature, hidden: Sequence[int], generator: th.Generator) -> None:
        super().__init__()
        n, width = len(signature.agents), max(signature.obs_dims)
        self.gaussian = GaussianEnsemble(1, signature.state_dim + n, width, hidden, generator)
        self.state_norm = Normalizer((signature.state_dim,))
        self.obs_norm = Normalizer((n, 1, width), constant_scale=1e-6)
        mask = th.zeros(n, 1, width)
        for i, dim in enumerate(signature.obs_dims):
            mask[i, :, :dim] = 1.0
        self.register_buffer("mask", mask)
        self.register_buffer("fitted", th.tensor(False))

    def forward(self, states: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """states (B, S) raw -> normalized obs mean, logvar (N, B, width)."""
        n, batch = self.mask.shape[0], states.shape[0]
        z = self.state_norm(states).unsqueeze(0).expand(n, batch, -1)
        ids = th.eye(n, dtype=z.dtype).unsqueeze(1).expand(n, batch, n)
        mean, logvar = self.gaussian(th.cat([z, ids], dim=-1).reshape(1, n * batch, -1))
        return mean.reshape(n, batch, -1), logvar.reshape(n, batch, -1)


class ProjectionNet(Trainable):
    """h_phi(s, agent) -> Gaussian over the agent's observation (paper eq. 18-19)."""

    def __init__(
        self,
        signature: EnvSignature,
        hidden: Sequence[int] = (128, 128),
        lr: float = 1e-3,
        weight_decay: float = 1e-5,
        bound_reg: float = 0.01,
        nll_beta: float = 0.5,
        seed: int = 0,
    ) -> None:
        self.config = {
            "signature": signature.to_dict(),
            "hidden": list(hidden),
            "lr": lr,
            "weight_decay": weight_decay,
            "bound_reg": bound_reg,
            "nll_beta": nll_beta,
            "seed": seed,
        }
        self.signature = signature
        self.generator = th.Generator().manual_seed(seed)
        self.net = _ProjectionModule(signature, hidden, self.generator)
        self.optimizer = th.optim.AdamW(self.net.parameters(), lr=lr, weight_decay=weight_decay)
        self._agents = signature.agents
        self._dims = signature.obs_dims

    def fit(
        self,
        buffer: ReplayBuffer,
        max_epochs: int | None = None,
        max_steps: int | None = None,
        holdout: float = 0.1,
        max_holdout: int = 5000,
        batch_size: int = 256,
        patience: int = 5,
    ) -> ProjectionReport:
        """Fit on the buffer's (next state, next observations) pairs; later calls continue from the
        current weights (normalizers are refitted on the current buffer)."""
        self.signature.require_same(buffer.signature, "the buffer", "the projection net")
        data = buffer.all()
        states = th.as_tensor(data.next_state)
        obs = th.stack(
            [F.pad(th.as_tensor(data.next_obs[a]), (0, max(self._dims) - d)) for a, d in zip(self._agents, self._dims)]
        )  # (N, n, width)
        net = self.net
        net.state_norm.fit(states)
        net.obs_norm.fit(obs, dims=1)
        targets = net.obs_norm(obs) * net.mask
        train, hold = split_indices(len(states), holdout, max_holdout, self.generator)
        reg, beta = self.config["bound_reg"], self.config["nll_beta"]

        def nll(rows: th.Tensor, beta: float = 0.0) -> th.Tensor:
            mean, logvar = net(states[rows])
            return gaussian_nll(mean, logvar, targets[:, rows], net.mask, beta).sum(0, keepdim=True)

        def loss_fn(idx: th.Tensor) -> th.Tensor:
            return nll(train[idx[0]], beta) + reg * net.gaussian.bound_penalty()

        result = train_members(
            list(net.gaussian.parameters()),
            self.optimizer,
            loss_fn,
            lambda: nll(hold),
            len(train),
            batch_size,
            max_epochs,
            max_steps,
            patience,
            self.generator,
        )
        net.fitted.fill_(True)
        with th.no_grad():
            mean, _ = net(states[hold])
            mse = float(((mean - targets[:, hold]) ** 2 * net.mask).sum() / (net.mask.sum() * len(hold)))
        return ProjectionReport(result.epochs, result.steps, result.train_loss, result.holdout_loss, mse)

    @th.no_grad()
    def predict(
        self, states: th.Tensor, sample: bool = False, generator: th.Generator | None = None
    ) -> dict[str, th.Tensor]:
        """Observations ``{agent: (B, o_i)}`` (dtype of ``states``) for global states (B, S):
        the Gaussian mean, or a draw from it with ``sample=True``."""
        self.require_fitted()
        mean, logvar = self.net(states.to(th.float32))
        if sample:
            mean = mean + th.exp(0.5 * logvar) * th.randn(mean.shape, generator=generator)
        obs = self.net.obs_norm.inverse(mean).to(states.dtype)
        return {agent: obs[i, :, :dim] for i, (agent, dim) in enumerate(zip(self._agents, self._dims))}
