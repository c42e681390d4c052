"""Backpropagation by hand through a plain MLP, for minibatch steps that skip autograd's engine.

A chain of linear layers with one elementwise activation f (ReLU or Tanh) between them (SB3's actor MLP
followed by its action head; the centralized critic), with input h_0 = x:

    h_l = f(h_{l-1} W_l^T + b_l)        (no f after the last layer)

Given g = dL/d(output) ``(N, out)``, the backward pass is, from the last layer down,

    dL/dW_l = g^T h_{l-1},    dL/db_l = sum_n g,    g <- (g W_l) * f'(h_{l-1})

with f' read off the saved outputs: ``[h > 0]`` for ReLU, ``1 - h^2`` for Tanh. At the minibatch sizes
of PPO on MuJoCo (~100 rows, 128-unit layers) a step is dominated by per-op overhead rather than FLOPs,
and this pass dispatches about half the ops of autograd's (no graph to build or walk). The forward is
the modules' own call (``F.linear``, as ``nn.Linear`` does; ``baddbmm`` when stacked), so outputs are bit
for bit the modules'; gradients equal autograd's up to float rounding.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch import nn

ACTIVATIONS = (nn.ReLU, nn.Tanh)  # the activations with a hand-written derivative
_activation_backward = {  # (dL/dh, h) -> dL/dz for h = f(z): grad [h > 0], grad (1 - h^2); one op each
    nn.ReLU: lambda grad, h: th.ops.aten.threshold_backward(grad, h, 0),
    nn.Tanh: th.ops.aten.tanh_backward,
}


Layer = nn.Linear | tuple[th.Tensor, th.Tensor]  # a module, or stacked (weights (A, out, in), biases (A, 1, out))


class Mlp:
    """A chain ``Linear (f Linear)*``, run and differentiated by hand on ``(N, in)`` inputs, or on
    ``(A, N, in)`` for agents' networks stacked into ``(A, ...)`` weights (one ``baddbmm`` per layer, as
    :func:`~marl_lookahead.algos.batched.stacked_forward`).

    :param layers: per linear layer, input first, its ``(weight, bias)``: ``(out, in)`` and ``(out,)``,
        or stacked ``(A, out, in)`` and ``(A, 1, out)``; gradients go to their ``.grad``.
    :param activation: the activation class between them (one of :data:`ACTIVATIONS`).
    """

    def __init__(self, layers: Sequence[tuple[th.Tensor, th.Tensor]], activation: type[nn.Module]) -> None:
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation={activation.__name__} has no hand-written derivative; allowed: ReLU, Tanh")
        self.layers = list(layers)
        self.activation = activation

    @classmethod
    def of(cls, modules: Sequence[Layer | nn.Module]) -> Mlp | None:
        """The :class:`Mlp` of ``modules`` (``nn.Linear`` or stacked ``(weights, biases)``, and activation
        modules) when they alternate linear, activation, ..., linear with one activation class of
        :data:`ACTIVATIONS` throughout; otherwise None (use autograd)."""
        linears, between = list(modules[0::2]), list(modules[1::2])
        if len(modules) % 2 == 0 or not all(type(layer) in (nn.Linear, tuple) for layer in linears):
            return None
        kinds = {type(layer) for layer in between}
        if len(kinds) > 1 or not kinds <= set(ACTIVATIONS):
            return None
        pairs = [(layer.weight, layer.bias) if isinstance(layer, nn.Linear) else layer for layer in linears]
        return cls(pairs, kinds.pop() if kinds else nn.ReLU)  # one linear layer: no activation is used

    @th.no_grad()
    def forward(self, x: th.Tensor) -> tuple[th.Tensor, list[th.Tensor]]:
        """``(..., N, in) -> (..., N, out)``, and the input of every linear layer (for :meth:`backward`)."""
        inputs = []
        activate = th.relu if self.activation is nn.ReLU else th.tanh
        for position, (weight, bias) in enumerate(self.layers):
            inputs.append(x)
            x = th.nn.functional.linear(x, weight, bias) if x.dim() == 2 else th.baddbmm(bias, x, weight.mT)
            if position < len(self.layers) - 1:
                x = activate(x)
        return x, inputs

    @th.no_grad()
    def backward(self, inputs: list[th.Tensor], grad: th.Tensor) -> None:
        """Write dL/dW and dL/db into every layer's ``.grad`` (replacing what was there), given ``inputs``
        from :meth:`forward` and ``grad`` = dL/d(output), shaped like the output."""
        for position in range(len(self.layers) - 1, -1, -1):
            (weight, bias), h = self.layers[position], inputs[position]
            weight.grad = grad.mT @ h
            bias.grad = grad.sum(-2).reshape(bias.shape)
            if position > 0:
                grad = grad @ weight
                grad = _activation_backward[self.activation](grad, h)
