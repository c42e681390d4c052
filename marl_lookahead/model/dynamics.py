"""A probabilistic ensemble dynamics model (paper section 3.3, eq. 15-17).

``E`` Gaussian MLPs map the normalized ``(s, a)`` to the mean and log-variance of the normalized
``(Delta s, r)``; all members run in one batched forward. Training minimizes the Gaussian NLL of
eq. 16 + 17 per member (plus a small penalty on the learned log-variance bounds), each member on its
own shuffle, with a holdout split, early stopping on the holdout NLL and per-member best snapshots.
``nll_beta`` (default 0.5; 0 is the paper's plain NLL) weights each dim's NLL term by its predicted
variance to the power beta, held constant in the gradient: same minimizers, but near-deterministic
dims (e.g. Ant's mostly-zero contact forces) no longer starve the rest (on Ant 2x4 after 10 epochs
the 27 body dims reach a normalized MSE of 0.38 instead of 0.91, the reward R^2 0.63 instead of 0.06).
The ``elites`` members with the lowest holdout MSE are used for prediction. For envs without
``is_terminal`` an ensemble of termination classifiers on the next state is fitted with it (binary
cross-entropy on the terminated flag), and for envs without ``obs_indices`` a :class:`ProjectionNet`
(eq. 18).

The reward has two heads (``reward_head``):

- ``"gaussian"`` (default): the reward is the last dim of the Gaussian above, as in the paper.
- ``"twohot"``: for sparse rewards (GRF's scoring reward is +1 on a goal and 0 on almost every
  step). The Gaussian collapses there: a rare +1 costs little NLL once its variance is inflated,
  the shared holdout NLL that drives early stopping is dominated by the state dims, and the mean
  stays near the base rate. A Gaussian on ``symlog(r)`` with its own early stopping collapses as
  well (on the sparse task of tests/test_model_reward_head.py, mean prediction on the held-out
  scoring rows: Gaussian head 0.23, a prototype symlog Gaussian below 0.06, two-hot 0.79). So this
  head is a separate ensemble of classifiers (:class:`~marl_lookahead.model.layers.TwoHotEnsemble`:
  two-hot cross-entropy over fixed symlog bins, the DreamerV3 recipe), fitted after the Gaussian
  (which then models Delta s only) with its own holdout early stopping. A classifier's loss on a
  rare class does not shrink with an inflated variance, and the fixed bins need no normalizer that
  a mostly-zero reward would degenerate and stay valid across refits, unlike a classifier over the
  distinct reward values seen, whose classes would change as new values appear. Its prediction
  ``symexp(E[symlog r])`` is below the mean for an uncertain outcome (for a goal with probability
  p: ``2^p - 1``) and exact for a certain one. It doubles the network cost of a model step (the
  classifiers use ``hidden`` too).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from marl_lookahead.model.buffer import ReplayBuffer
from marl_lookahead.model.layers import (
    EnsembleMLP,
    GaussianEnsemble,
    Normalizer,
    TwoHotEnsemble,
    gaussian_nll,
)
from marl_lookahead.model.projection import ProjectionNet, ProjectionReport
from marl_lookahead.model.signature import EnvSignature, env_method
from marl_lookahead.model.training import Trainable, split_indices, train_members
from marl_lookahead.validation import check_positive

REWARD_HEADS = ("gaussian", "twohot")
OPTIMIZER_IMPLS = (None, "foreach", "fused")  # AdamW implementations; None: PyTorch's default


@dataclass
class FitReport:
    """What :meth:`DynamicsEnsemble.fit` did and how good the result is on the holdout rows.

    ``holdout_loss[0]`` is before training, then one value per epoch (mean over members of the plain
    NLL); ``train_loss`` is the per-epoch mean training objective (beta-weighted NLL + bound penalty).
    ``holdout_mse`` (per member) and ``state_mse`` are in
    normalized target units (``state_mse``: the elite-mean prediction of Delta s, averaged over state
    dims; 1.0 means no better than predicting the mean); ``reward_r2`` is on raw rewards (NaN when
    every holdout reward is the same, where R^2 is undefined);
    ``termination_accuracy`` is the holdout accuracy of the termination classifiers, when learned.
    For sparse rewards, on the holdout rows with a nonzero reward (``reward_nonzero_rows`` of them):
    ``reward_nonzero_mean`` is the mean predicted reward, ``reward_nonzero_recall`` the fraction
    predicted with the right sign and at least half the true magnitude (both NaN without such rows);
    ``reward_zero_mean`` is the mean predicted reward on the zero-reward rows (NaN without any).
    Predictions are the elites' mean (``sample=False``).
    """

    epochs: int
    steps: int
    seconds: float
    train_loss: list[float]
    holdout_loss: list[float]
    holdout_mse: list[float]
    elites: list[int]
    state_mse: float
    reward_r2: float
    reward_nonzero_rows: int
    reward_nonzero_mean: float
    reward_nonzero_recall: float
    reward_zero_mean: float
    termination_accuracy: float | None
    projection: ProjectionReport | None
    stopped_early: bool


@dataclass
class ModelStep:
    """One predicted step for B rows: next states (B, S) in the input dtype, rewards (B,) and the
    ensemble disagreement (B,)."""

    next_states: th.Tensor
    rewards: th.Tensor
    disagreement: th.Tensor


class _DynamicsModule(nn.Module):
    def __init__(
        self,
        signature: EnvSignature,
        members: int,
        elites: int,
        hidden: Sequence[int],
        termination_hidden: Sequence[int] | None,
        reward_head: str,
        generator: th.Generator,
    ) -> None:
        super().__init__()
        s = signature.state_dim
        in_dim = s + signature.action_input_dim
        targets = s + 1 if reward_head == "gaussian" else s  # Delta s, and r for the Gaussian head
        self.gaussian = GaussianEnsemble(members, in_dim, targets, hidden, generator)
        self.termination = (
            None if termination_hidden is None else EnsembleMLP(members, s, 1, termination_hidden, generator)
        )
        two_hot = reward_head == "twohot"
        self.reward = TwoHotEnsemble(members, in_dim, hidden, generator) if two_hot else None
        self.input_norm = Normalizer((in_dim,))
        self.state_norm = Normalizer((s,))
        self.target_norm = Normalizer((targets,), constant_scale=1e-6)
        for name in ("state_low", "state_high"):
            self.register_buffer(name, th.zeros(s))
        self.register_buffer("elites", th.arange(elites))
        self.register_buffer("fitted", th.tensor(False))


class DynamicsEnsemble(Trainable):
    """``members`` Gaussian MLPs (s, a) -> (Delta s, r); predictions use the ``elites`` best members.

    ``reward_head``: ``"gaussian"`` or ``"twohot"`` (sparse rewards), see the module docstring.
    Disagreement is the root mean over the Gaussian's target dims (Delta s, and r with the Gaussian
    reward head) of the elite means' variance, in normalized units.
    ``optimizer_impl``: the AdamW implementation of the ensemble's optimizer (not the projection
    net's): None (PyTorch's default, the per-tensor for-loop on CPU), ``"foreach"`` (one call per
    operation over all tensors; the same numbers as the for-loop on CPU, bit for bit) or ``"fused"``
    (one kernel; equal up to float rounding). ``benchmarks/twin_fit_cost.py`` measures them.
    """

    def __init__(
        self,
        signature: EnvSignature,
        members: int = 7,
        elites: int = 5,
        hidden: Sequence[int] = (200, 200, 200, 200),
        termination_hidden: Sequence[int] | None = None,
        projection_hidden: Sequence[int] | None = None,
        lr: float = 1e-3,
        weight_decay: float = 1e-5,
        bound_reg: float = 0.01,
        nll_beta: float = 0.5,
        reward_head: str = "gaussian",
        seed: int = 0,
        optimizer_impl: str | None = None,
    ) -> None:
        if reward_head not in REWARD_HEADS:
            raise ValueError(f"reward_head={reward_head!r} is not allowed; use one of {REWARD_HEADS}")
        if optimizer_impl not in OPTIMIZER_IMPLS:
            raise ValueError(
                f"optimizer_impl={optimizer_impl!r} is not allowed; use one of {OPTIMIZER_IMPLS} "
                "(None: PyTorch's default AdamW)"
            )
        check_positive("members", members, integer=True)
        if not isinstance(elites, int) or not 1 <= elites <= members:
            raise ValueError(f"elites must be an integer in [1, members={members}], got {elites!r}")
        self.config = {
            "signature": signature.to_dict(),
            "members": members,
            "elites": elites,
            "hidden": list(hidden),
            "termination_hidden": None if termination_hidden is None else list(termination_hidden),
            "projection_hidden": None if projection_hidden is None else list(projection_hidden),
            "lr": lr,
            "weight_decay": weight_decay,
            "bound_reg": bound_reg,
            "nll_beta": nll_beta,
            "reward_head": reward_head,
            "seed": seed,
        }
        if optimizer_impl is not None:  # only when set: default models' configs and saved states are unchanged
            self.config["optimizer_impl"] = optimizer_impl
        self.signature = signature
        self.generator = th.Generator().manual_seed(seed)
        self.net = _DynamicsModule(signature, members, elites, hidden, termination_hidden, reward_head, self.generator)
        impl = {} if optimizer_impl is None else {optimizer_impl: True}
        self.optimizer = th.optim.AdamW(self.net.parameters(), lr=lr, weight_decay=weight_decay, **impl)
        self.projection = (
            None
            if projection_hidden is None
            else ProjectionNet(signature, projection_hidden, lr, weight_decay, bound_reg, nll_beta, seed + 1)
        )

    @classmethod
    def for_env(
        cls,
        env: Any,
        members: int = 7,
        elites: int = 5,
        hidden: Sequence[int] = (200, 200, 200, 200),
        termination_hidden: Sequence[int] = (64, 64),
        projection_hidden: Sequence[int] = (128, 128),
        **kwargs: Any,
    ) -> DynamicsEnsemble:
        """An unfitted ensemble for ``env``: with termination classifiers if the env has no
        ``is_terminal`` and a projection net if it has no ``obs_indices``."""
        return cls(
            EnvSignature.from_env(env),
            members,
            elites,
            hidden,
            termination_hidden=termination_hidden if env_method(env, "is_terminal") is None else None,
            projection_hidden=projection_hidden if env_method(env, "obs_indices") is None else None,
            **kwargs,
        )

    @property
    def learns_termination(self) -> bool:
        return self.net.termination is not None

    def fit(
        self,
        buffer: ReplayBuffer,
        max_epochs: int | None = None,
        max_steps: int | None = None,
        holdout: float = 0.1,
        max_holdout: int = 5000,
        batch_size: int = 256,
        patience: int = 5,
    ) -> FitReport:
        """Fit on every transition in ``buffer``, then the two-hot reward classifiers, the termination
        classifiers and the projection net, if any, likewise.

        Without limits training runs until early stopping; ``max_epochs`` / ``max_steps`` bound each
        part (use them for the incremental refits between trainer iterations: later calls continue
        from the current weights and optimizer state; normalizers and state ranges are refitted on
        the current buffer). Holdout: a random ``holdout`` fraction, at most ``max_holdout`` rows.
        """
        self.signature.require_same(buffer.signature, "the buffer", "the dynamics ensemble")
        started = time.perf_counter()
        data = buffer.all()
        states, next_states = th.as_tensor(data.state), th.as_tensor(data.next_state)
        inputs = th.cat([states, self.signature.encode_actions(data.actions, len(data))], dim=1)
        true_rewards = th.as_tensor(data.reward)
        net = self.net
        targets = next_states - states
        if net.reward is None:
            targets = th.cat([targets, true_rewards[:, None]], dim=1)
        net.input_norm.fit(inputs)
        net.target_norm.fit(targets)
        seen = th.cat([states, next_states])
        net.state_norm.fit(seen)
        net.state_low.copy_(seen.min(0).values)
        net.state_high.copy_(seen.max(0).values)
        x, y = net.input_norm(inputs), net.target_norm(targets)
        train, hold = split_indices(len(x), holdout, max_holdout, self.generator)
        budget = (len(train), batch_size, max_epochs, max_steps, patience, self.generator)
        members, reg = net.gaussian.members, self.config["bound_reg"]

        beta = self.config["nll_beta"]

        def nll(rows: th.Tensor, beta: float = 0.0) -> th.Tensor:
            batch = x[rows] if rows.dim() == 2 else x[rows].expand(members, -1, -1)
            return gaussian_nll(*net.gaussian(batch), y[rows], beta=beta)

        result = train_members(
            list(net.gaussian.parameters()),
            self.optimizer,
            lambda idx: nll(train[idx], beta) + reg * net.gaussian.bound_penalty(),
            lambda: nll(hold),
            *budget,
        )
        with th.no_grad():
            mean, _ = net.gaussian(x[hold].expand(members, -1, -1))
            member_mse = ((mean - y[hold]) ** 2).mean(dim=(1, 2))
            elites = th.argsort(member_mse)[: self.config["elites"]]
            net.elites.copy_(elites)
            prediction = mean[elites].mean(0)
            s = self.signature.state_dim
            state_mse = float(((prediction[:, :s] - y[hold, :s]) ** 2).mean())
        if net.reward is None:
            rewards = net.target_norm.inverse(prediction)[:, s]
        else:
            rewards = self._fit_reward(x, true_rewards, train, hold, budget)
        reward_quality = _reward_quality(rewards, true_rewards[hold])
        accuracy = None
        if net.termination is not None:
            accuracy = self._fit_termination(
                net.state_norm(next_states), th.as_tensor(data.terminated), train, hold, budget
            )
        net.fitted.fill_(True)
        projection = None
        if self.projection is not None:
            projection = self.projection.fit(buffer, max_epochs, max_steps, holdout, max_holdout, batch_size, patience)
        return FitReport(
            epochs=result.epochs,
            steps=result.steps,
            seconds=time.perf_counter() - started,
            train_loss=result.train_loss,
            holdout_loss=result.holdout_loss,
            holdout_mse=member_mse.tolist(),
            elites=sorted(elites.tolist()),
            state_mse=state_mse,
            **reward_quality,
            termination_accuracy=accuracy,
            projection=projection,
            stopped_early=result.stopped_early,
        )

    def _fit_reward(
        self, x: th.Tensor, rewards: th.Tensor, train: th.Tensor, hold: th.Tensor, budget: tuple
    ) -> th.Tensor:
        """Fit the two-hot reward classifiers on normalized inputs ``x`` (N, in) and raw rewards (N,);
        returns the elites' mean prediction on the holdout rows (H,)."""
        head, members = self.net.reward, self.net.gaussian.members
        targets = head.two_hot(rewards)

        def cross_entropy(rows: th.Tensor) -> th.Tensor:
            batch = x[rows] if rows.dim() == 2 else x[rows].expand(members, -1, -1)
            return head.cross_entropy(head(batch), targets[rows])

        train_members(
            list(head.parameters()),
            self.optimizer,
            lambda idx: cross_entropy(train[idx]),
            lambda: cross_entropy(hold),
            *budget,
        )
        with th.no_grad():
            elites = self.net.elites
            return head.expected(head(x[hold].expand(len(elites), -1, -1), elites)).mean(0)

    def _fit_termination(
        self,
        z: th.Tensor,
        terminated: th.Tensor,
        train: th.Tensor,
        hold: th.Tensor,
        budget: tuple,
    ) -> float:
        """Fit the termination classifiers on normalized next states ``z``; returns holdout accuracy."""
        head, labels = self.net.termination, terminated.to(th.float32)
        members = self.net.gaussian.members

        def bce(rows: th.Tensor) -> th.Tensor:
            rows = rows if rows.dim() == 2 else rows.expand(members, -1)
            logits = head(z[rows])[..., 0]
            return F.binary_cross_entropy_with_logits(logits, labels[rows], reduction="none").mean(-1)

        train_members(list(head.parameters()), self.optimizer, lambda idx: bce(train[idx]), lambda: bce(hold), *budget)
        with th.no_grad():
            predicted = th.sigmoid(head(z[hold].expand(members, -1, -1))[..., 0]).mean(0) > 0.5
        return float((predicted == terminated[hold]).float().mean())

    @th.no_grad()
    def step(
        self,
        states: th.Tensor,
        actions: th.Tensor,
        sample: bool = True,
        generator: th.Generator | None = None,
    ) -> ModelStep:
        """Predict one step from states (B, S) and encoded joint actions (B, A) (see
        :meth:`EnvSignature.encode_actions`). ``sample=True``: each row uses one elite drawn at random
        and a draw from its Gaussian (the two-hot reward head: that elite's expected reward);
        ``sample=False``: the mean of the elites' means. Outputs may be
        non-finite if the network is; callers must check (the model envs do)."""
        self.require_fitted()
        net = self.net
        elites = net.elites
        x = net.input_norm(th.cat([states.to(th.float32), actions], dim=1))
        members = x.expand(len(elites), -1, -1)
        mean, logvar = net.gaussian(members, elites)
        # two-hot head: each elite's expected reward (E', B)
        expected = None if net.reward is None else net.reward.expected(net.reward(members, elites))
        if sample:
            rows = th.arange(len(x))
            pick = th.randint(len(elites), (len(x),), generator=generator)
            noise = th.randn(mean.shape[1:], generator=generator)
            z = mean[pick, rows] + th.exp(0.5 * logvar[pick, rows]) * noise
            rewards = None if expected is None else expected[pick, rows]
        else:
            z = mean.mean(0)
            rewards = None if expected is None else expected.mean(0)
        disagreement = ((mean - mean.mean(0)) ** 2).mean(dim=(0, 2)).sqrt()  # th.var is slow on CPU here
        delta = net.target_norm.inverse(z)
        s = self.signature.state_dim
        rewards = delta[:, s] if rewards is None else rewards
        return ModelStep(states + delta[:, :s].to(states.dtype), rewards, disagreement)

    @th.no_grad()
    def is_terminal(self, states: th.Tensor) -> th.Tensor:
        """Learned termination of states (B, S): the members' mean probability > 0.5, bool (B,)."""
        self.require_fitted()
        if self.net.termination is None:
            raise RuntimeError("this ensemble has no termination classifiers (termination_hidden=None)")
        z = self.net.state_norm(states.to(th.float32))
        logits = self.net.termination(z.expand(self.net.gaussian.members, -1, -1))[..., 0]
        return th.sigmoid(logits).mean(0) > 0.5

    def predict(
        self, states: Any, actions: Any, sample: bool = True, generator: th.Generator | None = None
    ) -> tuple[Any, Any, Any]:
        """``(next_states (B, S), rewards (B,), disagreement (B,))`` for ``states`` (B, S) and
        ``actions`` ``{agent: (B, act_dim)}`` (Discrete: ``(B,)``); numpy in gives numpy out."""
        self.require_fitted()
        as_numpy = isinstance(states, np.ndarray)
        states = th.as_tensor(states)
        if states.dim() != 2 or states.shape[1] != self.signature.state_dim:
            raise ValueError(f"states must have shape (B, {self.signature.state_dim}), got {tuple(states.shape)}")
        out = self.step(states, self.signature.encode_actions(actions, len(states)), sample, generator)
        result = (out.next_states, out.rewards, out.disagreement)
        return tuple(t.numpy() for t in result) if as_numpy else result

    def state_range(self, margin: float) -> tuple[th.Tensor, th.Tensor]:
        """The range of states seen in the last fit, widened by ``margin`` times its width each side."""
        self.require_fitted()
        width = self.net.state_high - self.net.state_low
        return self.net.state_low - margin * width, self.net.state_high + margin * width

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["projection"] = None if self.projection is None else self.projection.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`, also one saved before ``reward_head`` existed (a Gaussian one)."""
        state = {**state, "config": {"reward_head": "gaussian", **state["config"]}}
        super().load_state_dict(state)
        if self.projection is not None:
            self.projection.load_state_dict(state["projection"])


def _reward_quality(predicted: th.Tensor, true: th.Tensor) -> dict[str, Any]:
    """The reward fields of :class:`FitReport` for predicted and true holdout rewards (H,)."""
    spread = float(((true - true.mean()) ** 2).sum())
    nonzero = true != 0
    hits = (th.sign(predicted) == th.sign(true)) & (predicted.abs() >= 0.5 * true.abs())
    nan = float("nan")
    return {
        "reward_r2": float(1 - ((predicted - true) ** 2).sum() / spread) if spread > 1e-12 else nan,
        "reward_nonzero_rows": int(nonzero.sum()),
        "reward_nonzero_mean": float(predicted[nonzero].mean()) if bool(nonzero.any()) else nan,
        "reward_nonzero_recall": float(hits[nonzero].float().mean()) if bool(nonzero.any()) else nan,
        "reward_zero_mean": float(predicted[~nonzero].mean()) if bool((~nonzero).any()) else nan,
    }
