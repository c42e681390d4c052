"""Rollout data: the per-agent :class:`RolloutBatch` record and its collection on a vectorized env."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch as th
from gymnasium import spaces

from marl_lookahead.algos.batched import BatchedActors
from marl_lookahead.algos.policies import Agent, action_distribution, draw_actions
from marl_lookahead.envs.contract import VectorEnv
from marl_lookahead.envs.vector import make_vec

if TYPE_CHECKING:
    from marl_lookahead.algos.normalization import Normalizer


@dataclass
class AgentBatch:
    """One agent's part of a rollout; leading axes ``(T, n)`` = (steps, envs).

    :param obs: ``(T, n, *obs_shape)`` observation the action was chosen on.
    :param next_obs: ``(T, n, *obs_shape)`` observation after the step (the ended episode's last one).
    :param actions: ``(T, n, *act_shape)`` raw sampled actions (Box: unclipped float32, Discrete: int64).
    :param log_prob: ``(T, n)`` log-probability of ``actions`` under the behaviour policy mu.
    :param action_mask: ``(T, n, A)`` bool, the action mask in force when ``actions`` were sampled
        (envs with action masks; the behaviour log-probs are under it); None for unmasked envs.
    """

    obs: np.ndarray
    next_obs: np.ndarray
    actions: np.ndarray
    log_prob: np.ndarray
    action_mask: np.ndarray | None = None


@dataclass
class RolloutBatch:
    """Data sampled by a behaviour policy mu; shared arrays have leading axes ``(T, n)``.

    :param agents: ``{agent: AgentBatch}``.
    :param state: ``(T, n, S)`` global state before each step.
    :param next_state: ``(T, n, S)`` global state after each step (the final state where an episode
        ended, so truncated episodes can bootstrap from it).
    :param reward: ``(T, n)`` shared team reward.
    :param terminated: ``(T, n)`` bool, the episode reached a terminal state (no bootstrap).
    :param truncated: ``(T, n)`` bool, the episode was cut by a time limit (bootstrap from next_state).
    :param valid: ``(T, n)`` bool, False where the env returned NaN/inf and was reset
        (``on_non_finite="reset"``): such steps are left out of training; None: all True.
    :param raw: the same steps as the env gave them, when this batch holds what the networks see
        (normalized observations, states and rewards, :class:`~marl_lookahead.algos.normalization.Normalizer`);
        None: this batch is the env's own.
    """

    agents: dict[str, AgentBatch]
    state: np.ndarray
    next_state: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    valid: np.ndarray | None = None
    raw: RolloutBatch | None = None

    def __post_init__(self) -> None:
        if self.valid is None:
            self.valid = np.ones(self.reward.shape, dtype=bool)

    @property
    def env_batch(self) -> RolloutBatch:
        """The steps as the env gave them (``raw``, or this batch itself)."""
        return self if self.raw is None else self.raw

    @property
    def n_steps(self) -> int:
        return self.reward.shape[0]

    @property
    def n_envs(self) -> int:
        return self.reward.shape[1]

    @property
    def size(self) -> int:
        return self.reward.size


def flatten(x: np.ndarray) -> np.ndarray:
    """``(T, n, ...)`` -> ``(T * n, ...)``: the steps of every env copy on one axis, time-major (a view
    where numpy can make one)."""
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


@th.no_grad()
def sample_actions(
    models: Mapping[str, Agent],
    obs: Mapping[str, np.ndarray],
    deterministic: bool = False,
    masks: Mapping[str, np.ndarray] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Each agent's raw action and its log-probability on a batch of observations ``{agent: (n, ...)}``.

    :param masks: ``{agent: (n, A) bool}`` action masks (MaskablePPO agents): masked-out actions are
        never sampled (nor chosen when ``deterministic``) and the log-probs are under the mask.
    :return: ``(actions {agent: (n, *act_shape)}, log_probs {agent: (n,)})``.
    """
    actions, log_probs = {}, {}
    for agent, model in models.items():
        policy = model.policy
        mask = None if masks is None else th.as_tensor(masks[agent], device=policy.device)
        dist = action_distribution(model, th.as_tensor(obs[agent], device=policy.device), mask)
        actions[agent], log_probs[agent] = draw_actions(model, dist, deterministic)
    return actions, log_probs


def action_sampler(models: Mapping[str, Agent], batched: bool = False) -> Callable[..., tuple[dict, dict]]:
    """``fn(obs, deterministic=False, masks=None) -> (actions, log_probs)``: :func:`sample_actions` on
    ``models``, or with ``batched`` a :class:`BatchedActors` on their current weights."""
    if batched:
        return BatchedActors(models).sample
    return functools.partial(sample_actions, models)


def env_actions(models: Mapping[str, Agent], actions: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The actions the env receives: Box actions clipped to the agent's bounds, Discrete as is."""
    out = {}
    for agent, action in actions.items():
        space = models[agent].action_space
        out[agent] = np.clip(action, space.low, space.high) if isinstance(space, spaces.Box) else action
    return out


class RolloutCollector:
    """Steps a vector env (:class:`~marl_lookahead.envs.contract.VectorEnv`) with the agents' policies
    and records :class:`RolloutBatch` es.

    Keeps the envs' current observations (and action masks, on masked envs) between calls (episodes
    continue across rollouts) and the returns and lengths of the episodes in progress. With a vector
    env that resets copies on NaN/inf (``on_non_finite="reset"``), those steps are marked invalid in the
    batch and the episodes they cut short are not reported; so are the lost steps of restarted env
    actors (``info["worker_restarted"]``). ``batched_actors=True`` samples with :class:`BatchedActors`
    (one forward pass per group of same-shaped actors; equal to the per-agent path up to float32
    rounding, not bit for bit). With a ``normalizer`` the policies act on normalized observations and
    :meth:`collect` returns the normalized batch (the env's own as its ``raw``); the collector keeps
    the env's raw observations and never changes the normalizer's statistics.
    """

    def __init__(
        self, vec_env: VectorEnv, seed: int | None = None, batched_actors: bool = False,
        normalizer: Normalizer | None = None,
    ) -> None:  # fmt: skip
        self.vec_env, self.batched_actors, self.normalizer = vec_env, bool(batched_actors), normalizer
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Reset every env (copy ``i`` seeded with ``seed + i``) and the episode counters."""
        self.obs, info = self.vec_env.reset(seed=seed)
        self.state = info["state"]
        self.masks: dict[str, np.ndarray] | None = info.get("action_masks")
        self.episode_return = np.zeros(self.vec_env.num_envs)
        self.episode_length = np.zeros(self.vec_env.num_envs, dtype=np.int64)

    def state_dict(self) -> dict[str, np.ndarray]:
        """Copies of what the next :meth:`collect` continues from: ``obs/<agent>`` (n, ...), ``state``
        (n, S), the running ``episode_return`` / ``episode_length`` (n,) and, on masked envs,
        ``mask/<agent>`` (n, A)."""
        arrays = {f"obs/{agent}": value for agent, value in self.obs.items()}
        arrays.update({f"mask/{agent}": value for agent, value in (self.masks or {}).items()})
        arrays.update(state=self.state, episode_return=self.episode_return, episode_length=self.episode_length)
        return {key: np.array(value, copy=True) for key, value in arrays.items()}

    def load_state_dict(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Continue from a :meth:`state_dict` (the envs themselves are restored separately)."""
        self.obs = {agent: np.array(arrays[f"obs/{agent}"]) for agent in self.obs}
        if self.masks is not None:
            self.masks = {agent: np.array(arrays[f"mask/{agent}"]) for agent in self.masks}
        self.state = np.array(arrays["state"])
        self.episode_return = np.array(arrays["episode_return"])
        self.episode_length = np.array(arrays["episode_length"])

    def collect(
        self, behaviour: Mapping[str, Agent], n_steps: int, on_step: Callable[[int], None] | None = None
    ) -> tuple[RolloutBatch, list[tuple[float, int]], list[float]]:
        """Run ``n_steps`` steps of every env with the behaviour policies mu (under the envs' action
        masks, where they give them); ``on_step(n_envs)`` runs after each vector step (a progress bar).

        :return: the batch, the ``(return, length)`` of every episode that ended in it and the success
            flags (0.0 / 1.0) of those of them whose env reported one (``info["episode_success"]``).
        """
        for model in behaviour.values():
            model.policy.set_training_mode(False)
        drop_non_finite = self.vec_env.on_non_finite == "reset"
        steps, episodes, successes = [], [], []
        sample = action_sampler(behaviour, self.batched_actors)  # stacks the current weights once
        for _ in range(n_steps):
            seen = self.obs if self.normalizer is None else self.normalizer.obs(self.obs)
            actions, log_prob = sample(seen, masks=self.masks)
            obs, reward, terminated, truncated, info = self.vec_env.step(env_actions(behaviour, actions))
            valid = ~info["non_finite"] if drop_non_finite else np.ones(len(reward), dtype=bool)
            if "worker_restarted" in info:  # a restarted env actor's lost step (backend="ray")
                valid &= ~info["worker_restarted"]
            success = info.get("episode_success")
            steps.append(
                dict(
                    obs=self.obs,
                    next_obs=info["final_obs"],
                    actions=actions,
                    log_prob=log_prob,
                    action_mask=self.masks,
                    state=self.state,
                    next_state=info["final_state"],
                    reward=reward,
                    terminated=terminated,
                    truncated=truncated,
                    valid=valid,
                )
            )
            self.episode_return += reward
            self.episode_length += 1
            for i in np.flatnonzero(info["done"]):
                if valid[i]:
                    episodes.append((float(self.episode_return[i]), int(self.episode_length[i])))
                    if success is not None and not np.isnan(success[i]):
                        successes.append(float(success[i]))
                self.episode_return[i], self.episode_length[i] = 0.0, 0
            self.obs, self.state, self.masks = obs, info["state"], info.get("action_masks")
            if on_step is not None:
                on_step(len(reward))

        def stack(key: str, agent: str | None = None) -> np.ndarray:
            return np.stack([step[key] if agent is None else step[key][agent] for step in steps])

        keys = ("obs", "next_obs", "actions", "log_prob")
        if steps[0]["action_mask"] is not None:
            keys += ("action_mask",)
        batch = RolloutBatch(
            agents={a: AgentBatch(*(stack(k, a) for k in keys)) for a in behaviour},
            state=stack("state"),
            next_state=stack("next_state"),
            reward=stack("reward").astype(np.float64),
            terminated=stack("terminated").astype(bool),
            truncated=stack("truncated").astype(bool),
            valid=stack("valid"),
        )
        if self.normalizer is not None:
            batch = self.normalizer.batch(batch)
        return batch, episodes, successes


def evaluate_policies(
    models: Mapping[str, Agent],
    env_id: str,
    n_episodes: int,
    deterministic: bool = True,
    seed: int | None = None,
    max_envs: int = 16,
    batched_actors: bool = False,
    normalizer: Normalizer | None = None,
    **env_kwargs,
) -> dict[str, object]:
    """Play ``n_episodes`` full episodes (at most ``max_envs`` at once) and report their returns.

    Episode ``k`` runs in an env seeded with ``seed + k``. Global torch RNG state is left untouched. Every
    batch has the same number of env copies (a jitted native vector env compiles once); the copies of the
    last batch beyond ``n_episodes`` are not counted.
    Actions are chosen under the env's action masks where it gives them; ``batched_actors`` and
    ``normalizer`` (the policies see its normalized observations) as in :class:`RolloutCollector`.

    :return: ``{"mean_return", "std_return", "returns", "mean_length", "lengths"}``, plus
        ``"success_rate"`` (over the episodes that report one) when the env reports success.
    """
    returns: list[float] = []
    lengths: list[int] = []
    successes: list[float] = []
    sample = action_sampler(models, batched_actors)
    with th.random.fork_rng(devices=[]):
        n = min(max_envs, n_episodes)
        while len(returns) < n_episodes:
            counted = min(n, n_episodes - len(returns))
            first = None if seed is None else seed + len(returns)
            with make_vec(env_id, n, seed=first, **env_kwargs) as vec_env:
                obs, info = vec_env.reset(seed=first)
                total, length = np.zeros(n), np.zeros(n, dtype=np.int64)
                success = np.full(n, np.nan)
                running = np.arange(n) < counted  # only each counted env's first episode counts
                while running.any():
                    masks = info.get("action_masks")
                    seen = obs if normalizer is None else normalizer.obs(obs)
                    actions, _ = sample(seen, deterministic=deterministic, masks=masks)
                    obs, reward, _, _, info = vec_env.step(env_actions(models, actions))
                    total += np.where(running, reward, 0.0)
                    length += running
                    ending = running & info["done"]
                    success[ending] = info["episode_success"][ending]
                    running &= ~info["done"]
            returns += total[:counted].tolist()
            lengths += length[:counted].tolist()
            successes += success[:counted][~np.isnan(success[:counted])].tolist()
    result = {
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "returns": returns,
        "mean_length": float(np.mean(lengths)),
        "lengths": lengths,
    }
    if successes:
        result["success_rate"] = float(np.mean(successes))
    return result
