"""SB3 adapter: one stock ``PPO("MlpPolicy")`` per agent (``sb3_contrib.MaskablePPO("MlpPolicy")`` on
envs with action masks), and the checks a user's models must pass.

Agents stay ordinary SB3 models (``PPO.load(zip).predict(obs)`` needs SB3 only;
``MaskablePPO.load(zip).predict(obs, action_masks=mask)`` needs sb3-contrib). The trainer uses their
``policy`` (``get_distribution``, ``evaluate_actions``, ``optimizer``; masked ones take ``action_masks=``)
and their per-agent hyperparameters; the centralized critic lives outside them.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Mapping
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from sb3_contrib.common.maskable.policies import MaskableActorCriticPolicy
from stable_baselines3 import PPO
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.preprocessing import preprocess_obs

from marl_lookahead.envs.checks import infos_have_action_masks

SUPPORTED_ACTION_SPACES = (spaces.Box, spaces.Discrete)
SHARED_HYPERPARAMETERS = ("gamma", "gae_lambda", "n_steps")
Agent = PPO | MaskablePPO  # one agent's model: MaskablePPO on envs with action masks, else PPO
LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
FUSED_ADAM = {"eps": 1e-5, "fused": True}  # SB3's Adam for PPO (eps 1e-5), one fused kernel per step


class SpaceSource(Protocol):
    """Anything with PettingZoo-style per-agent spaces (a ``ParallelEnv`` or a ``VecParallelEnv``)."""

    possible_agents: list[str]

    def observation_space(self, agent: str) -> spaces.Space: ...

    def action_space(self, agent: str) -> spaces.Space: ...


class _SpaceStub(gym.Env):
    """A ``gym.Env`` that only carries one agent's spaces, so SB3 can build a model for that agent."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raise RuntimeError("this PPO model belongs to a multi-agent Trainer; train it with Trainer.learn")

    def step(self, action):
        raise RuntimeError("this PPO model belongs to a multi-agent Trainer; train it with Trainer.learn")


def agent_models(
    env: str | SpaceSource,
    *,
    seed: int | None = None,
    device: str = "cpu",
    masked: bool | None = None,
    **ppo_kwargs: Any,
) -> dict[str, Agent]:
    """One stock ``PPO("MlpPolicy")`` per agent of ``env``, built on that agent's spaces; on an env with
    action masks one ``sb3_contrib.MaskablePPO("MlpPolicy")`` per agent instead.

    :param env: a registered env id (``"mamujoco/HalfCheetah-2x3-v0"``) or an env with per-agent spaces.
    :param seed: agent ``i`` (in ``possible_agents`` order) gets ``seed + i``, so the agents differ.
    :param device: torch device of every model.
    :param masked: build MaskablePPO models; None (default): exactly when the env gives action masks
        (:func:`env_has_action_masks`).
    :param ppo_kwargs: any ``PPO`` / ``MaskablePPO`` argument (``learning_rate``, ``n_epochs``,
        ``policy_kwargs``, ...), the same for every agent. Unless ``policy_kwargs`` names an
        ``optimizer_class`` or ``optimizer_kwargs``, the policies use SB3's Adam in its fused form
        (``optimizer_kwargs=FUSED_ADAM``: the same update up to float rounding, one kernel per step).
    :return: ``{agent: PPO}`` (``{agent: MaskablePPO}`` when masked).
    """
    for name in ("env", "policy"):
        if name in ppo_kwargs:
            raise ValueError(f"agent_models builds {name!r} itself; do not pass {name}=")
    source = _as_space_source(env)
    try:
        masked = env_has_action_masks(source) if masked is None else bool(masked)
    finally:
        if source is not env:
            source.close()  # only its spaces (and whether it gives masks) are needed
    check_env_spaces(source, masked)
    model_class = MaskablePPO if masked else PPO
    n_steps = ppo_kwargs.get("n_steps", 2048)
    policy_kwargs = dict(ppo_kwargs.get("policy_kwargs") or {})
    if not {"optimizer_class", "optimizer_kwargs"} & set(policy_kwargs):
        ppo_kwargs = {**ppo_kwargs, "policy_kwargs": {**policy_kwargs, "optimizer_kwargs": dict(FUSED_ADAM)}}
    models = {}
    for i, agent in enumerate(source.possible_agents):
        stub = _SpaceStub(source.observation_space(agent), source.action_space(agent))
        with warnings.catch_warnings():  # SB3 sizes its own (unused) buffer by the stub: silence its hints
            warnings.filterwarnings("ignore", message=".*mini-batch size.*")
            # SB3 insists on n_steps * n_envs > 1 for its own buffer; the trainer's batch is n_steps * n_envs
            kwargs = {**ppo_kwargs, "n_steps": max(2, n_steps)}
            model = model_class("MlpPolicy", stub, seed=None if seed is None else seed + i, device=device, **kwargs)
        model.n_steps = n_steps
        models[agent] = model
    return models


def env_has_action_masks(env: SpaceSource) -> bool:
    """Whether ``env`` gives per-agent action masks: a vector env's ``has_action_masks``; a
    ``ParallelEnv`` is reset once and its infos are read; a source of spaces only has none."""
    flag = getattr(env, "has_action_masks", None)
    if flag is not None:
        return bool(flag)
    if not callable(getattr(env, "reset", None)):
        return False
    infos = env.reset()[1]
    if hasattr(env, "num_envs"):  # a vector env of another kind: the batched key of the shared interface
        return "action_masks" in infos
    return infos_have_action_masks(infos, list(env.possible_agents))


def check_env_spaces(env: SpaceSource, masked: bool = False) -> None:
    """Raise ``ValueError`` if some agent's spaces cannot be trained (the agent and space are named);
    ``masked``: the env gives action masks, which need Discrete actions."""
    for agent in env.possible_agents:
        obs_space, act_space = env.observation_space(agent), env.action_space(agent)
        if isinstance(obs_space, (spaces.Dict, spaces.Tuple)):
            raise ValueError(f"{agent}: observation space {obs_space} is not supported; use a flat (Box) one")
        if not isinstance(act_space, SUPPORTED_ACTION_SPACES):
            raise ValueError(
                f"{agent}: action space {act_space} is not supported; allowed: Box (finite bounds), Discrete"
            )
        if isinstance(act_space, spaces.Box) and not (
            np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))
        ):
            raise ValueError(
                f"{agent}: Box action space {act_space} has infinite bounds (low={act_space.low}, "
                f"high={act_space.high}); Gaussian actions are clipped to the bounds, so they must be finite"
            )
        if masked and not isinstance(act_space, spaces.Discrete):
            raise ValueError(f"{agent}: the env gives action masks, which need Discrete actions; got {act_space}")


def check_models(models: Mapping[str, Agent], env: SpaceSource) -> None:
    """Check that ``models`` has one supported model per agent of ``env`` with matching spaces:
    ``MaskablePPO`` where the env gives action masks (:func:`env_has_action_masks`), else ``PPO``.

    Raises ``TypeError``/``ValueError`` naming the agent and the problem.
    """
    if not isinstance(models, Mapping):
        raise TypeError(f"models must be a dict {{agent: PPO}}, got {type(models).__name__}")
    agents = list(env.possible_agents)
    missing = [a for a in agents if a not in models]
    extra = [a for a in models if a not in agents]
    if missing or extra:
        raise ValueError(f"models must have exactly the agents {agents}; missing: {missing}, unknown: {extra}")
    masked = env_has_action_masks(env)
    for agent in agents:
        _check_model(agent, models[agent], env.observation_space(agent), env.action_space(agent), masked)


def _check_model(agent: str, model: Any, obs_space: spaces.Space, act_space: spaces.Space, masked: bool) -> None:
    names = f"{type(model).__name__} {type(getattr(model, 'policy', None)).__name__}"
    if "Recurrent" in names or hasattr(getattr(model, "policy", None), "lstm_actor"):
        raise ValueError(f"{agent}: recurrent policies ({names}) are not supported; use stable_baselines3.PPO")
    if masked:
        if not isinstance(model, MaskablePPO):
            raise ValueError(
                f"{agent}: the env gives action masks, so every agent must be an sb3_contrib.MaskablePPO "
                f"model (masked sampling and updates), got {type(model).__name__}; agent_models(env) "
                "builds them"
            )
        if not isinstance(model.policy, MaskableActorCriticPolicy):
            raise TypeError(f"{agent}: expected a MaskableActorCriticPolicy, got {type(model.policy).__name__}")
    else:
        if "Maskable" in names:
            raise ValueError(
                f"{agent}: maskable policies ({names}) need an env that gives action masks and this one "
                "gives none; use stable_baselines3.PPO"
            )
        if not isinstance(model, PPO):
            raise TypeError(f"{agent}: expected a stable_baselines3.PPO model, got {type(model).__name__}")
        if not isinstance(model.policy, ActorCriticPolicy):
            raise TypeError(f"{agent}: expected an ActorCriticPolicy, got {type(model.policy).__name__}")
    if model.use_sde:
        raise ValueError(f"{agent}: use_sde=True (gSDE) is not supported; build the PPO with use_sde=False")
    problem = _obs_mismatch(model.observation_space, obs_space)
    if problem:
        raise ValueError(
            f"{agent}: model observation space {model.observation_space} does not match the env's "
            f"{obs_space}: {problem}"
        )
    problem = _action_mismatch(model.action_space, act_space)
    if problem:
        raise ValueError(
            f"{agent}: model action space {model.action_space} does not match the env's {act_space}: {problem}"
        )


def _obs_mismatch(model_space: spaces.Space, env_space: spaces.Space) -> str:
    """Why an observation space cannot serve the env's (dtype and bounds may differ), or ``""``."""
    if type(model_space) is not type(env_space):
        return f"type {type(model_space).__name__} vs {type(env_space).__name__}"
    if model_space.shape != env_space.shape:
        return f"shape {model_space.shape} vs {env_space.shape}"
    if isinstance(env_space, spaces.Discrete) and model_space.n != env_space.n:
        return f"n {model_space.n} vs {env_space.n}"
    return ""


def _action_mismatch(model_space: spaces.Space, env_space: spaces.Space) -> str:
    """Why an action space differs from the env's (type, shape, n, start or bounds), or ``""``."""
    problem = _obs_mismatch(model_space, env_space)
    if problem:
        return problem
    if isinstance(env_space, spaces.Discrete) and model_space.start != env_space.start:
        return f"start {model_space.start} vs {env_space.start}"
    if isinstance(env_space, spaces.Box) and not (
        np.array_equal(model_space.low, env_space.low) and np.array_equal(model_space.high, env_space.high)
    ):
        return f"bounds [{model_space.low}, {model_space.high}] vs [{env_space.low}, {env_space.high}]"
    return ""


def shared_hyperparameters(models: Mapping[str, Agent], **overrides: float | int | None) -> dict[str, Any]:
    """Resolve the hyperparameters all agents must share (``gamma``, ``gae_lambda``, ``n_steps``).

    A non-None override wins and is written into every model (so saved zips agree); otherwise the
    models must agree, else ``ValueError`` names the parameter and each agent's value.
    """
    resolved = {}
    for name in SHARED_HYPERPARAMETERS:
        value = overrides.get(name)
        if value is None:
            values = {agent: getattr(model, name) for agent, model in models.items()}
            if len(set(values.values())) > 1:
                raise ValueError(
                    f"{name} differs between agents ({values}); set the same {name} on every model or "
                    f"pass {name}= to the Trainer"
                )
            value = next(iter(values.values()))
        for model in models.values():
            setattr(model, name, value)
        resolved[name] = value
    return resolved


def clone_models(models: Mapping[str, Agent]) -> dict[str, Agent]:
    """Independent copies of the agents' policies and optimizer states (hyperparameters included).

    The env, logger and SB3's own rollout buffer are shared with the originals, never copied.
    """
    clones = {}
    for agent, model in models.items():
        shared = (
            "env",
            "_logger",
            "rollout_buffer",
            "_vec_normalize_env",
            "ep_info_buffer",
            "ep_success_buffer",
        )
        memo = {id(getattr(model, name)): getattr(model, name) for name in shared if hasattr(model, name)}
        clones[agent] = copy.deepcopy(model, memo)
    return clones


def action_distribution(model: Agent, obs: th.Tensor, mask: th.Tensor | None = None) -> Any:
    """The agent's SB3 action distribution on ``obs`` (N, ...); with ``mask`` (N, A) bool (MaskablePPO
    agents) masked-out actions get probability 0."""
    if mask is None:
        return model.policy.get_distribution(obs)
    return model.policy.get_distribution(obs, action_masks=mask)


def log_prob_and_entropy(
    model: Agent, obs: th.Tensor, actions: th.Tensor, mask: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """Log-probabilities ``(N,)`` of ``actions`` under the agent's policy on ``obs`` (masked by ``mask`` as
    in :func:`action_distribution`) and the mean entropy (a scalar; minus the mean log-probability where
    the distribution has no closed-form entropy), differentiable in the policy's parameters.

    SB3's stock Gaussian policy (``PPO("MlpPolicy")`` on Box actions) is evaluated on its own modules
    without building SB3's distribution objects, with the same arithmetic (mean m = action_net(actor
    MLP(features)), sigma = exp(log_std)):
    ``log pi(a|o) = sum_d -(a_d - m_d)^2 / (2 sigma_d^2) - log sigma_d - log sqrt(2 pi)`` and
    ``H = sum_d 1/2 + log sqrt(2 pi) + log sigma_d`` (the same for every row).
    """
    policy = model.policy
    if mask is None and type(policy) is ActorCriticPolicy and type(policy.action_dist) is DiagGaussianDistribution:
        features = policy.pi_features_extractor(preprocess_obs(obs, policy.observation_space, policy.normalize_images))
        mean = policy.action_net(policy.mlp_extractor.forward_actor(features))
        return gaussian_log_prob_and_entropy(mean, policy.log_std, actions)
    dist = action_distribution(model, obs, mask)
    log_prob, entropy = dist.log_prob(actions), dist.entropy()
    return log_prob, entropy.mean() if entropy is not None else -log_prob.mean()


def gaussian_log_prob_and_entropy(
    mean: th.Tensor, log_std: th.Tensor, actions: th.Tensor
) -> tuple[th.Tensor, th.Tensor]:
    """The diagonal Gaussian's log-probabilities ``sum_d -(a_d - m_d)^2 / (2 sigma_d^2) - log sigma_d -
    log sqrt(2 pi)`` of ``actions`` and its entropy ``sum_d 1/2 + log sqrt(2 pi) + log sigma_d``.

    ``mean``, ``actions``: ``(..., N, D)``; ``log_std``: ``(D,)`` or broadcastable ``(..., 1, D)`` (sigma =
    exp(log_std)). Returns ``(..., N)`` log-probabilities and the entropy of shape ``log_std.shape[:-1]``.
    """
    log_prob = (-((actions - mean) ** 2) / (2 * th.exp(log_std) ** 2) - log_std - LOG_SQRT_2PI).sum(-1)
    return log_prob, (0.5 + LOG_SQRT_2PI + log_std).sum(-1)


def draw_actions(model: Agent, dist: Any, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Raw actions ``(n, *act_shape)`` drawn from the agent's SB3 distribution ``dist`` (its mode when
    ``deterministic``) and their log-probabilities ``(n,)``."""
    action = dist.get_actions(deterministic=deterministic)
    log_prob = dist.log_prob(action).cpu().numpy()
    return action.cpu().numpy().reshape(len(log_prob), *model.action_space.shape), log_prob


def evaluate_actions(
    model: Agent, obs: th.Tensor, actions: th.Tensor, mask: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
    """``policy.evaluate_actions`` (values, log-probs, entropy), under ``mask`` as in
    :func:`action_distribution`."""
    if mask is None:
        return model.policy.evaluate_actions(obs, actions)
    return model.policy.evaluate_actions(obs, actions, action_masks=mask)


def _as_space_source(env: str | SpaceSource) -> SpaceSource:
    if isinstance(env, str):
        from marl_lookahead.envs.registry import make

        return make(env)
    if not all(hasattr(env, name) for name in ("possible_agents", "observation_space", "action_space")):
        raise TypeError(f"env must be an env id or a PettingZoo ParallelEnv, got {type(env).__name__}")
    return env
