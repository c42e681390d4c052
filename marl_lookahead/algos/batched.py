"""Batched actor forward passes: agents whose policy networks have the same shapes run as one call.

Each agent's SB3 policy stays the source of truth: :meth:`BatchedActors.refresh` copies the current
weights of every group into stacked ``(A, ...)`` tensors (:func:`stack_layers`, a few ``torch.stack``
calls; the rollout calls it once per collection, after every update), the actor MLP and action head then
run as one ``torch.baddbmm`` per layer on ``(A, n, features)`` (:func:`stacked_forward`, also the
forward of MAPPO's stacked update, :mod:`~marl_lookahead.algos.stacked_update`), and each agent's own
SB3 distribution object turns its slice into actions and log-probs (sampled in agent order, so the torch
RNG is drawn exactly as by the per-agent path). Agents that fit no group (other shapes, masks, other
policy or distribution classes) run their own ``get_distribution`` call.

Not bit-identical: ``baddbmm`` and SB3's ``nn.Linear`` (``addmm``) round differently for some shapes
(e.g. a layer with one output unit), by a few float32 ulps; so the batched path is opt-in
(``Trainer(..., batched_actors=True)``), and the default rollout is the per-agent one.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import CategoricalDistribution, DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from marl_lookahead.algos.policies import Agent, action_distribution, draw_actions

# a stacked linear layer (weights (A, out, in), biases (A, 1, out)), or an activation module
StackedLayer = tuple[th.Tensor, th.Tensor] | nn.Module


def actor_layers(policy: ActorCriticPolicy) -> list[nn.Module] | None:
    """The actor's modules (MLP then action head), or None when it is not a plain MLP on flat obs."""
    if type(policy) is not ActorCriticPolicy or not isinstance(policy.pi_features_extractor, FlattenExtractor):
        return None
    if type(policy.action_dist) not in (DiagGaussianDistribution, CategoricalDistribution):
        return None
    if not isinstance(policy.observation_space, spaces.Box) or len(policy.observation_space.shape) != 1:
        return None
    layers = [*policy.mlp_extractor.policy_net, policy.action_net]
    if not all(isinstance(layer, nn.Linear) or len(list(layer.parameters())) == 0 for layer in layers):
        return None
    return layers


def layer_signature(policy: ActorCriticPolicy, layers: list[nn.Module]) -> tuple:
    """What must agree for two actors to run as one stacked network: distribution class, observation
    shape, device and every layer's type and parameter shapes."""
    return (
        type(policy.action_dist),
        policy.observation_space.shape,
        policy.device,
        tuple((type(layer), tuple(p.shape for p in layer.parameters())) for layer in layers),
    )


def stack_layers(layer_lists: list[list[nn.Module]]) -> list[StackedLayer]:
    """The layers of same-shaped actors (one :func:`actor_layers` list per agent) as stacked tensors:
    per linear layer ``(weights (A, out, in), biases (A, 1, out))``, new tensors (no autograd history);
    activations are shared."""
    stacked: list[StackedLayer] = []
    for position, layer in enumerate(layer_lists[0]):
        if isinstance(layer, nn.Linear):
            weights = th.stack([layers[position].weight.detach() for layers in layer_lists])
            biases = th.stack([layers[position].bias.detach() for layers in layer_lists]).unsqueeze(1)
            stacked.append((weights, biases))
        else:
            stacked.append(layer)  # an activation: no parameters, the same for every agent
    return stacked


def stacked_forward(stacked: list[StackedLayer], x: th.Tensor) -> th.Tensor:
    """The stacked network on ``x`` ``(A, n, in)`` -> ``(A, n, out)``: one ``baddbmm`` per linear layer."""
    for layer in stacked:
        x = th.baddbmm(layer[1], x, layer[0].transpose(1, 2)) if isinstance(layer, tuple) else layer(x)
    return x


class BatchedActors:
    """Samples every agent's actions like :func:`marl_lookahead.algos.rollout.sample_actions`, with one
    batched forward pass per group of same-shaped actors (groups: :attr:`groups`, lists of agents)."""

    def __init__(self, models: Mapping[str, Agent]) -> None:
        self.models = dict(models)
        by_signature: dict[tuple, list[str]] = {}
        self._layers = {}
        for agent, model in self.models.items():
            layers = actor_layers(model.policy)
            if layers is not None:
                self._layers[agent] = layers
                by_signature.setdefault(layer_signature(model.policy, layers), []).append(agent)
        self.groups = [group for group in by_signature.values() if len(group) > 1]
        self._group_of = {agent: i for i, group in enumerate(self.groups) for agent in group}
        self._stacked: list[list[StackedLayer]] = []
        self.refresh()

    @th.no_grad()
    def refresh(self) -> None:
        """Copy the agents' current actor weights into the stacked tensors (call after every update)."""
        self._stacked = [stack_layers([self._layers[agent] for agent in group]) for group in self.groups]

    @th.no_grad()
    def sample(
        self,
        obs: Mapping[str, np.ndarray],
        deterministic: bool = False,
        masks: Mapping[str, np.ndarray] | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """``(actions {agent: (n, *act_shape)}, log_probs {agent: (n,)})`` as ``sample_actions`` gives."""
        outputs = [self._forward(i, obs) for i in range(len(self.groups))]
        actions, log_probs = {}, {}
        for agent, model in self.models.items():
            policy = model.policy
            if agent in self._group_of and masks is None:
                group = self._group_of[agent]
                out = outputs[group][self.groups[group].index(agent)]
                if isinstance(policy.action_dist, DiagGaussianDistribution):
                    dist = policy.action_dist.proba_distribution(out, policy.log_std)
                else:
                    dist = policy.action_dist.proba_distribution(action_logits=out)
            else:
                mask = None if masks is None else th.as_tensor(masks[agent], device=policy.device)
                dist = action_distribution(model, th.as_tensor(obs[agent], device=policy.device), mask)
            actions[agent], log_probs[agent] = draw_actions(model, dist, deterministic)
        return actions, log_probs

    def _forward(self, group: int, obs: Mapping[str, np.ndarray]) -> th.Tensor:
        """The group's action-head outputs ``(A, n, out)`` (Gaussian means or logits)."""
        device = self.models[self.groups[group][0]].policy.device
        x = th.as_tensor(np.stack([obs[agent] for agent in self.groups[group]]), device=device).float()
        return stacked_forward(self._stacked[group], x)
