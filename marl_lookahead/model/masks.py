"""Action masks in the model twin: the env's own rule on states, or a learned per-agent classifier.

:class:`~marl_lookahead.model.BatchedModelEnv` needs the action masks of model states it has never seen
in the real env. Where the real env has ``action_mask_from_state(agent, states (B, S)) -> (B, A) bool``
that rule is used (:func:`rule_masks`); otherwise a :class:`MaskClassifier` fitted on the replay
buffer's ``(state, mask)`` rows predicts them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from torch import nn

from marl_lookahead.model.buffer import ReplayBuffer
from marl_lookahead.model.signature import EnvSignature

MaskRule = Callable[[str, np.ndarray], np.ndarray]


def rule_masks(rule: MaskRule, signature: EnvSignature, states: th.Tensor) -> dict[str, th.Tensor]:
    """``{agent: (B, A) bool}`` from the env's ``action_mask_from_state`` on ``states`` (B, S).

    Raises ``ValueError`` naming the agent when the rule returns another shape or a row that allows
    no action.
    """
    masks = {}
    for agent, spec in zip(signature.agents, signature.actions):
        mask = np.asarray(rule(agent, states.numpy())).astype(bool)
        if mask.shape != (len(states), spec.dim):
            raise ValueError(
                f"env.action_mask_from_state({agent!r}, states) returned shape {mask.shape} for "
                f"{len(states)} states; expected ({len(states)}, {spec.dim})"
            )
        if not mask.any(axis=1).all():
            row = int(np.flatnonzero(~mask.any(axis=1))[0])
            raise ValueError(f"env.action_mask_from_state({agent!r}, states) allows no action in row {row}")
        masks[agent] = th.as_tensor(mask)
    return masks


class MaskClassifier(nn.Module):
    """Per agent, an MLP from the global state (S,) to one logit per action: P(action allowed | state).

    Trained with binary cross-entropy on the buffer's ``(state, mask)`` rows (inputs normalized by the
    mean / std of the states of the last fit). :meth:`predict` allows an action when its predicted
    probability is >= 0.5, and never returns a row that allows nothing: such a row allows only the most
    likely action. Deterministic for a seed (its own torch generator draws the minibatches).

    :param signature: the env's signature; every agent needs Discrete actions.
    :param hidden: hidden layer sizes of each agent's MLP.
    :param lr: Adam learning rate.
    :param seed: seeds the initial weights and the minibatch draws.
    """

    def __init__(
        self,
        signature: EnvSignature,
        hidden: Sequence[int] = (64, 64),
        lr: float = 1e-3,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        boxes = [a for a, spec in zip(signature.agents, signature.actions) if spec.kind != "discrete"]
        if boxes:
            raise ValueError(f"action masks need Discrete actions for every agent; {boxes} have Box actions")
        self.signature = signature
        self.generator = th.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)
        with th.random.fork_rng(devices=[]):  # the global torch RNG is left untouched
            th.manual_seed(int(th.randint(2**31, (1,), generator=self.generator)))
            nets = {
                agent: _mlp(signature.state_dim, hidden, spec.dim)
                for agent, spec in zip(signature.agents, signature.actions)
            }
            self.nets = nn.ModuleDict(nets)
        self.register_buffer("mean", th.zeros(signature.state_dim))
        self.register_buffer("std", th.ones(signature.state_dim))
        self.register_buffer("fitted", th.zeros((), dtype=th.bool))
        self.optimizer = th.optim.Adam(self.nets.parameters(), lr=lr)

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted)

    def fit(self, buffer: ReplayBuffer, steps: int, batch_size: int = 256) -> float:
        """``steps`` Adam steps on minibatches of the buffer's rows; returns the fraction of mask entries
        the classifier then gets wrong on the whole buffer."""
        buffer.signature.require_same(self.signature, "the buffer", "the mask classifier")
        if not buffer.has_masks:
            raise ValueError("the buffer stores no action masks; build it with masks=True")
        data = buffer.all()
        states = th.as_tensor(data.state)
        targets = {agent: th.as_tensor(mask, dtype=th.float32) for agent, mask in data.masks.items()}
        self.mean.copy_(states.mean(0))
        self.std.copy_(states.std(0, unbiased=False).clamp_min(1e-6))
        inputs = (states - self.mean) / self.std
        for _ in range(int(steps)):
            idx = th.randint(len(states), (batch_size,), generator=self.generator)
            loss = sum(
                nn.functional.binary_cross_entropy_with_logits(net(inputs[idx]), targets[agent][idx])
                for agent, net in self.nets.items()
            )
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
        self.fitted.fill_(True)
        predicted = self.predict(states)
        wrong = [(predicted[agent] != targets[agent].bool()).float().mean() for agent in self.nets]
        return float(th.stack(wrong).mean())

    @th.no_grad()
    def predict(self, states: th.Tensor) -> dict[str, th.Tensor]:
        """``{agent: (B, A) bool}`` masks for ``states`` (B, S): probability >= 0.5 allowed, and at least
        the most likely action in every row."""
        if not self.is_fitted:
            raise RuntimeError("the mask classifier is not fitted; call fit(buffer, steps) first")
        inputs = (states.to(self.mean.dtype) - self.mean) / self.std
        masks = {}
        for agent, net in self.nets.items():
            logits = net(inputs)
            mask = logits >= 0.0  # sigmoid(logit) >= 0.5
            best = nn.functional.one_hot(logits.argmax(1), logits.shape[1]).bool()
            masks[agent] = th.where(mask.any(1, keepdim=True), mask, best)
        return masks

    def checkpoint(self) -> dict[str, Any]:
        """Weights, normalizer, optimizer and generator state (``torch.load(weights_only=True)``)."""
        return {
            "model": self.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def restore(self, checkpoint: dict[str, Any]) -> None:
        """Load a :meth:`checkpoint`."""
        self.load_state_dict(checkpoint["model"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        self.generator.set_state(checkpoint["generator"])


def _mlp(inputs: int, hidden: Sequence[int], outputs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(inputs, width), nn.ReLU()]
        inputs = width
    return nn.Sequential(*layers, nn.Linear(inputs, outputs))
