"""Running normalization of what the networks see, as SB3's ``VecNormalize`` does it: each agent's
observations and the critic's global state become ``clip((x - mean) / sqrt(var + eps))`` per entry,
and the team reward is divided by the running standard deviation of the discounted return of each env
copy (then clipped).

The statistics are fitted on the real env's transitions only, once per iteration after the real
update: every rollout, update and evaluation of an iteration (the lookahead's model rollouts
included) sees the same map. The lookahead's twin models the env as it is: its buffer holds raw
states, observations and rewards, and its rollouts are normalized like the real ones before the
policies and the critic see them.

Export: :meth:`Normalizer.folded` writes the affine map into a copy of an agent's first Linear layers,
so its SB3 zip acts on raw observations with SB3 alone (exact while no entry is clipped:
``rollout/obs_clip_fraction`` logs how often one is).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor

from marl_lookahead.algos.policies import Agent, clone_models
from marl_lookahead.algos.rollout import RolloutBatch, flatten
from marl_lookahead.algos.utils import check_positive

EPSILON = 1e-8  # added to the variance before the square root, as VecNormalize does


class RunningMeanStd:
    """Mean and variance per entry of a stream of arrays ``(N, *shape)``, merged batch by batch with
    the parallel-variance formula; starts at mean 0, variance 1 with a pseudo-count of ``1e-4``
    (SB3's ``RunningMeanStd``)."""

    def __init__(self, shape: tuple[int, ...] = ()) -> None:
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = 1e-4

    def update(self, x: np.ndarray) -> None:
        """Merge a batch ``x`` of shape ``(N, *shape)`` (N >= 1)."""
        x = np.asarray(x, dtype=np.float64)
        n = x.shape[0]
        if n == 0:
            return
        batch_mean, batch_var = x.mean(axis=0), x.var(axis=0)
        delta = batch_mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        """``sqrt(var + 1e-8)``, the divisor of the normalization."""
        return np.sqrt(self.var + EPSILON)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": np.array(self.count)}

    def load_state_dict(self, state: Mapping[str, np.ndarray]) -> None:
        self.mean = np.array(state["mean"], dtype=np.float64)
        self.var = np.array(state["var"], dtype=np.float64)
        self.count = float(state["count"])


class Normalizer:
    """The trainer's observation, state and reward normalization (see the module docstring).

    :param obs_spaces: ``{agent: Box observation space}``.
    :param state_dim: size S of the flat global state (None: no critic state).
    :param n_envs: real env copies (one discounted return each, for the reward scale).
    :param gamma: discount of the running return the reward is scaled by.
    :param observations: normalize observations and states.
    :param reward: scale rewards by the running std of the discounted return.
    :param clip_observations: normalized observations and states are clipped to ``[-c, c]``.
    :param clip_reward: scaled rewards are clipped to ``[-c, c]``.
    """

    def __init__(
        self,
        obs_spaces: Mapping[str, spaces.Space],
        state_dim: int | None,
        n_envs: int,
        gamma: float,
        *,
        observations: bool = True,
        reward: bool = False,
        clip_observations: float = 10.0,
        clip_reward: float = 10.0,
    ) -> None:
        check_positive("clip_observations", clip_observations)
        check_positive("clip_reward", clip_reward)
        if observations:
            for agent, space in obs_spaces.items():
                if not isinstance(space, spaces.Box):
                    raise ValueError(
                        f"normalize_observations=True is not allowed with {agent}'s observation space {space}: "
                        "only Box observations can be normalized; use normalize_observations=False"
                    )
        self.observations, self.reward = bool(observations), bool(reward)
        self.clip_observations, self.clip_reward, self.gamma = float(clip_observations), float(clip_reward), gamma
        self.obs_rms = {agent: RunningMeanStd(space.shape) for agent, space in obs_spaces.items()}
        self.state_rms = None if state_dim is None else RunningMeanStd((state_dim,))
        self.return_rms = RunningMeanStd()
        self.returns = np.zeros(n_envs)  # each real env copy's discounted return so far

    # ------------------------------------------------------------------ applying the statistics
    def _normalize(self, x: np.ndarray, rms: RunningMeanStd) -> np.ndarray:
        out = np.clip((x - rms.mean) / rms.std, -self.clip_observations, self.clip_observations)
        return out.astype(x.dtype, copy=False)

    def obs(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """What the policies see of observations ``{agent: (..., *obs_shape)}`` (unchanged without
        observation normalization)."""
        if not self.observations:
            return dict(obs)
        return {agent: self._normalize(x, self.obs_rms[agent]) for agent, x in obs.items()}

    def state(self, state: np.ndarray) -> np.ndarray:
        """What the critic sees of global states ``(..., S)``."""
        if not self.observations or self.state_rms is None:
            return state
        return self._normalize(state, self.state_rms)

    def scaled_reward(self, reward: np.ndarray) -> np.ndarray:
        """Rewards divided by the running std of the discounted return, clipped (unchanged without
        reward scaling)."""
        if not self.reward:
            return reward
        return np.clip(reward / self.return_rms.std, -self.clip_reward, self.clip_reward)

    def batch(self, raw: RolloutBatch) -> RolloutBatch:
        """The batch the update sees: observations, states and rewards normalized, the env's own in
        ``raw`` (``.raw`` of the result)."""
        agents = {}
        for agent, part in raw.agents.items():
            obs = self.obs({agent: part.obs})[agent]
            agents[agent] = replace(part, obs=obs, next_obs=self.obs({agent: part.next_obs})[agent])
        return replace(
            raw, agents=agents, state=self.state(raw.state), next_state=self.state(raw.next_state),
            reward=self.scaled_reward(raw.reward), raw=raw,
        )  # fmt: skip

    def clip_logs(self, batch: RolloutBatch) -> dict[str, float]:
        """``rollout/`` values: the fraction of observation (all agents) and state entries of a
        normalized batch's valid steps that sit at the clip bound (where export's fold is not exact)."""
        if not self.observations:
            return {}
        valid = flatten(batch.valid)
        if not valid.any():
            return {}

        def at_bound(x: np.ndarray) -> np.ndarray:
            return np.abs(flatten(x)[valid]).reshape(-1) >= self.clip_observations

        obs = np.concatenate([at_bound(part.obs) for part in batch.agents.values()])
        logs = {"obs_clip_fraction": float(obs.mean())}
        if self.state_rms is not None:
            logs["state_clip_fraction"] = float(at_bound(batch.state).mean())
        return logs

    # ------------------------------------------------------------------ fitting the statistics
    def update(self, raw: RolloutBatch) -> None:
        """Merge a real batch's valid steps (raw, as the env gave them) into the statistics; the
        discounted return of each env copy runs on across batches and restarts at episode ends."""
        valid = raw.valid
        if self.observations:
            rows = flatten(valid)
            for agent, part in raw.agents.items():
                self.obs_rms[agent].update(flatten(part.obs)[rows])
            if self.state_rms is not None:
                self.state_rms.update(flatten(raw.state)[rows])
        if self.reward:
            done = raw.terminated | raw.truncated
            for t in range(raw.n_steps):
                self.returns = np.where(valid[t], self.returns * self.gamma + raw.reward[t], self.returns)
                self.return_rms.update(self.returns[valid[t]])
                self.returns[done[t] | ~valid[t]] = 0.0

    # ------------------------------------------------------------------ export
    def folded(self, agent: str, model: Agent) -> Agent:
        """A copy of ``model`` whose policy acts on raw observations as ``model`` does on normalized
        ones: ``W (x - mean) / std + b = (W / std) x + (b - W mean / std)`` in the first Linear layer of
        the actor and of the value head (exact while no entry is clipped). ``model`` is not changed."""
        clone = clone_models({agent: model})[agent]
        if not self.observations:
            return clone
        rms = self.obs_rms[agent]
        scale = th.as_tensor(1.0 / rms.std).reshape(-1)
        shift = th.as_tensor(rms.mean).reshape(-1)
        with th.no_grad():
            for layer in input_layers(clone):
                weight = layer.weight.double() * scale.to(layer.weight.device)
                layer.bias.copy_(layer.bias.double() - weight @ shift.to(layer.weight.device))
                layer.weight.copy_(weight)
        return clone

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, np.ndarray]:
        """Every statistic as flat arrays (``obs/<agent>/mean`` ..., ``state/...``, ``return/...``,
        ``returns``), for ``np.savez``."""
        arrays = {f"obs/{a}/{k}": v for a, rms in self.obs_rms.items() for k, v in rms.state_dict().items()}
        if self.state_rms is not None:
            arrays.update({f"state/{k}": v for k, v in self.state_rms.state_dict().items()})
        arrays.update({f"return/{k}": v for k, v in self.return_rms.state_dict().items()})
        arrays["returns"] = self.returns.copy()
        return arrays

    def load_state_dict(self, arrays: Mapping[str, np.ndarray]) -> None:
        def sub(prefix: str) -> dict[str, np.ndarray]:
            return {k: arrays[f"{prefix}/{k}"] for k in ("mean", "var", "count")}

        for agent, rms in self.obs_rms.items():
            rms.load_state_dict(sub(f"obs/{agent}"))
        if self.state_rms is not None:
            self.state_rms.load_state_dict(sub("state"))
        self.return_rms.load_state_dict(sub("return"))
        self.returns = np.array(arrays["returns"], dtype=np.float64)


def input_layers(model: Agent) -> list[th.nn.Linear]:
    """The Linear layers that read an agent's (flattened) observation: the first of the actor's and of
    the value's MLP (the action / value head itself where the MLP is empty).

    :raises ValueError: the policy reads observations another way (a features extractor other than
        ``FlattenExtractor``, or gSDE reading them directly), so its input cannot be folded.
    """
    policy = model.policy
    extractors = {policy.features_extractor, getattr(policy, "pi_features_extractor", None)}
    extractors |= {getattr(policy, "vf_features_extractor", None)}
    if not all(e is None or isinstance(e, FlattenExtractor) for e in extractors):
        raise ValueError(
            f"normalize_observations=True is not allowed with a {type(policy.features_extractor).__name__} "
            "features extractor: the normalization is folded into the first Linear layer at export; use "
            "FlattenExtractor (MlpPolicy) or normalize_observations=False"
        )
    extractor = policy.mlp_extractor
    pi, vf = extractor.policy_net, extractor.value_net
    if getattr(policy, "use_sde", False) and len(pi) == 0:
        raise ValueError("normalize_observations=True is not allowed with gSDE on an empty actor MLP (net_arch)")
    layers = [pi[0] if len(pi) else policy.action_net, vf[0] if len(vf) else policy.value_net]
    for layer in layers:
        if not isinstance(layer, th.nn.Linear):
            raise ValueError(f"cannot fold the normalization into a {type(layer).__name__} first layer")
    return layers


def raw_observation_models(models: Mapping[str, Agent], normalizer: Normalizer | None) -> dict[str, Agent]:
    """Models that act on the env's raw observations: ``models`` themselves without observation
    normalization, else :meth:`Normalizer.folded` copies (what :meth:`Trainer.save` writes as zips)."""
    if normalizer is None or not normalizer.observations:
        return dict(models)
    return {agent: normalizer.folded(agent, model) for agent, model in models.items()}


def make_normalizer(
    models: Mapping[str, Agent], state_dim: int | None, n_envs: int, gamma: float, **options: Any
) -> Normalizer | None:
    """The trainer's :class:`Normalizer` (None when neither observations nor reward are normalized),
    after checking that every agent's first layers can take the export's fold."""
    for name in ("observations", "reward"):
        if not isinstance(options[name], bool):
            raise TypeError(f"normalize_{name}={options[name]!r} is not allowed; use True or False")
    if not options["observations"] and not options["reward"]:
        check_positive("clip_observations", options["clip_observations"])
        check_positive("clip_reward", options["clip_reward"])
        return None
    normalizer = Normalizer(
        {agent: model.observation_space for agent, model in models.items()}, state_dim, n_envs, gamma, **options
    )
    if normalizer.observations:
        for model in models.values():
            input_layers(model)
    return normalizer


__all__ = ["Normalizer", "RunningMeanStd", "input_layers", "make_normalizer", "raw_observation_models"]
