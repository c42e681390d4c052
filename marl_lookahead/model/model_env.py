"""The learned-model twin of an env: a batched torch form for trainers and a PettingZoo form.

Both start model trajectories from real states in the replay buffer and step them with a fitted
:class:`DynamicsEnsemble`. Per step and row:

* non-finite predictions (state, reward or disagreement) never leave the model: the row keeps its
  previous state, gets reward 0 and its trajectory ends as truncated (``info["non_finite"]``);
* predicted states are clipped to the range seen in the last fit widened by ``clip_margin`` of its
  width (and to ``state_space``'s bounds) (``info["clipped"]``);
* termination is the env's ``is_terminal(states)`` where it exists, else the ensemble's learned
  ``is_terminal`` (mean probability > 0.5), both on the predicted next state;
* a trajectory is truncated at ``horizon`` steps, and optionally when the ensemble disagreement
  exceeds ``max_disagreement`` (``info["cut_by_disagreement"]``);
* local observations are exact gathers ``state[obs_indices(agent)]`` where the env has
  ``obs_indices``, else the projection net's mean;
* action masks (envs that give them): the env's ``action_mask_from_state(agent, states)`` where it
  exists, else a fitted :class:`~marl_lookahead.model.masks.MaskClassifier` (see ``model/masks.py``),
  for every returned state (a restarted row's new start state after an episode end).

Running totals of these events are kept in ``counts``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead.envs.validation import check_actions
from marl_lookahead.model.buffer import ReplayBuffer
from marl_lookahead.model.dynamics import DynamicsEnsemble
from marl_lookahead.model.masks import MaskClassifier, rule_masks
from marl_lookahead.model.signature import EnvSignature, env_method
from marl_lookahead.validation import check_positive

COUNTERS = ("steps", "episodes", "terminated", "truncated", "cut_by_disagreement", "non_finite", "clipped")


class BatchedModelEnv:
    """``batch_size`` model trajectories stepped at once; no Python loop over the batch.

    Layout as :class:`marl_lookahead.VecParallelEnv`, in torch: ``reset() -> (obs, info)`` with obs
    ``{agent: (B, o_i)}`` and ``info["state"]`` (B, S); ``step(actions)`` with actions
    ``{agent: (B, d_i)}`` (Discrete: ``(B,)`` ints) returns ``(obs, rewards (B,), terminated (B,),
    truncated (B,), info)``. Finished rows restart in the same step from a state drawn uniformly from
    the newest ``start_window`` buffer transitions (all, if None); ``info["final_state"]`` /
    ``info["final_obs"]`` hold the last state / obs of the ended trajectories (for bootstrapping);
    ``info["done"]``, ``info["disagreement"]``, ``info["non_finite"]``, ``info["clipped"]`` and
    ``info["cut_by_disagreement"]`` are (B,). The start pool is re-read from the buffer at each reset.

    Action masks: for an env with ``action_mask_from_state`` (its rule is used) or whose buffer stores
    masks (then ``mask_model``, a fitted :class:`MaskClassifier`, predicts them), :attr:`action_masks`
    and ``info["action_masks"]`` are ``{agent: (B, A) bool}`` for the returned states after every
    reset and step; otherwise :attr:`action_masks` is None and the key is absent.
    """

    def __init__(
        self,
        env: Any,
        dynamics: DynamicsEnsemble,
        buffer: ReplayBuffer,
        horizon: int = 10,
        batch_size: int = 400,
        start_window: int | None = None,
        sample: bool = True,
        max_disagreement: float | None = None,
        clip_margin: float = 0.1,
        dtype: th.dtype = th.float32,
        seed: int | None = None,
        mask_model: MaskClassifier | None = None,
    ) -> None:
        signature = EnvSignature.from_env(env)
        signature.require_same(dynamics.signature, "the dynamics ensemble", "the env")
        signature.require_same(buffer.signature, "the buffer", "the env")
        check_positive("horizon", horizon, integer=True)
        check_positive("batch_size", batch_size, integer=True)
        check_positive("start_window", start_window, integer=True, none_ok=True)
        check_positive("max_disagreement", max_disagreement, none_ok=True)
        if not clip_margin >= 0:
            raise ValueError(f"clip_margin must be >= 0, got {clip_margin!r}")
        self.is_terminal = env_method(env, "is_terminal")
        if self.is_terminal is None and not dynamics.learns_termination:
            raise ValueError(
                "the env has no is_terminal(states) and the ensemble learns no termination; "
                "build it with DynamicsEnsemble.for_env(env) or termination_hidden=(...)"
            )
        obs_indices = env_method(env, "obs_indices")
        if obs_indices is None and dynamics.projection is None:
            raise ValueError(
                "the env has no obs_indices(agent) and the ensemble has no projection net; "
                "build it with DynamicsEnsemble.for_env(env) or projection_hidden=(...)"
            )
        self.indices = None if obs_indices is None else _gather_indices(signature, obs_indices)
        self.mask_rule = env_method(env, "action_mask_from_state")
        if self.mask_rule is None and buffer.has_masks and mask_model is None:
            raise ValueError(
                "the buffer stores action masks but the env has no action_mask_from_state(agent, states); "
                "pass mask_model=MaskClassifier(signature) fitted on the buffer"
            )
        self.mask_model = None if self.mask_rule is not None or not buffer.has_masks else mask_model
        self.action_masks: dict[str, th.Tensor] | None = None
        self.signature, self.dynamics, self.buffer = signature, dynamics, buffer
        self.horizon, self.num_envs, self.start_window = int(horizon), int(batch_size), start_window
        self.sample, self.max_disagreement, self.clip_margin, self.dtype = (
            sample,
            max_disagreement,
            clip_margin,
            dtype,
        )
        self.possible_agents = list(signature.agents)
        self.state_space = env.state_space
        self._observation_spaces = {a: env.observation_space(a) for a in self.possible_agents}
        self._action_spaces = {a: env.action_space(a) for a in self.possible_agents}
        self._space_low = th.as_tensor(env.state_space.low, dtype=dtype)
        self._space_high = th.as_tensor(env.state_space.high, dtype=dtype)
        self.generator = th.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)
        self.counts = dict.fromkeys(COUNTERS, 0)
        self._states: th.Tensor | None = None
        self._steps = th.zeros(self.num_envs, dtype=th.long)
        self._pool = th.zeros(0, signature.state_dim, dtype=dtype)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def state(self) -> th.Tensor:
        """Current states (B, S)."""
        if self._states is None:
            raise RuntimeError("call reset() before state()")
        return self._states.clone()

    def reset(
        self, seed: int | None = None, start_states: Any = None
    ) -> tuple[dict[str, th.Tensor], dict[str, th.Tensor]]:
        """Start every row: from ``start_states`` (B, S) if given, else from buffer states; reseeds
        the sampling RNG when ``seed`` is given."""
        self.dynamics.require_fitted()
        if seed is not None:
            self.generator.manual_seed(seed)
        window = len(self.buffer) if self.start_window is None else self.start_window
        self._pool = th.as_tensor(self.buffer.recent_states(window), dtype=self.dtype)
        if start_states is None:
            states = self._draw(self.num_envs)
        else:
            states = th.as_tensor(start_states).to(self.dtype).clone()
            expected = (self.num_envs, self.signature.state_dim)
            if tuple(states.shape) != expected:
                raise ValueError(f"start_states must have shape {expected}, got {tuple(states.shape)}")
            if not bool(th.isfinite(states).all()):
                raise ValueError("start_states contains NaN or inf")
        self._states = states
        self._steps.zero_()
        info = {"state": states.clone()}
        self._set_masks(states, info)
        return self._observe(states), info

    def step(self, actions: dict[str, Any]):
        """Advance every row one model step (see the class docstring for the returned layout)."""
        if self._states is None:
            raise RuntimeError("call reset() before step()")
        states = self._states
        out = self.dynamics.step(
            states, self.signature.encode_actions(actions, self.num_envs), self.sample, self.generator
        )
        finite = th.isfinite(out.next_states).all(1) & th.isfinite(out.rewards) & th.isfinite(out.disagreement)
        next_states = th.where(finite[:, None], out.next_states, states)
        rewards = th.where(finite, out.rewards, 0.0).to(self.dtype)
        disagreement = th.where(finite, out.disagreement, 0.0)
        low, high = (bound.to(self.dtype) for bound in self.dynamics.state_range(self.clip_margin))
        low, high = th.maximum(low, self._space_low), th.minimum(high, self._space_high)
        clipped = ((next_states < low) | (next_states > high)).any(1)
        next_states = th.clamp(next_states, low, high)
        terminated = self._terminal(next_states) & finite
        self._steps += 1
        cut = th.zeros_like(finite)
        if self.max_disagreement is not None:
            cut = (disagreement > self.max_disagreement) & finite & ~terminated
        truncated = ~terminated & ((self._steps >= self.horizon) | cut | ~finite)
        done = terminated | truncated
        final_obs = self._observe(next_states)
        obs, states = final_obs, next_states
        if bool(done.any()):
            states = next_states.clone()
            states[done] = self._draw(int(done.sum()))
            self._steps[done] = 0
            fresh = self._observe(states[done])
            obs = {agent: value.clone() for agent, value in final_obs.items()}
            for agent in obs:
                obs[agent][done] = fresh[agent]
        self._states = states
        self._count(done, terminated, truncated, cut, ~finite, clipped)
        info = {
            "state": states.clone(),
            "final_state": next_states,
            "final_obs": final_obs,
            "done": done,
            "disagreement": disagreement,
            "cut_by_disagreement": cut,
            "non_finite": ~finite,
            "clipped": clipped,
        }
        self._set_masks(states, info)
        return obs, rewards, terminated, truncated, info

    @property
    def masked(self) -> bool:
        """Whether this twin gives action masks."""
        return self.mask_rule is not None or self.mask_model is not None

    def masks_of(self, states: th.Tensor) -> dict[str, th.Tensor]:
        """``{agent: (B, A) bool}`` action masks of ``states`` (B, S): the env's rule, else the
        classifier's prediction."""
        if self.mask_rule is not None:
            return rule_masks(self.mask_rule, self.signature, states)
        if self.mask_model is None:
            raise ValueError("this twin has no action masks (the env gives none)")
        return self.mask_model.predict(states)

    def _set_masks(self, states: th.Tensor, info: dict[str, Any]) -> None:
        if self.masked:
            self.action_masks = self.masks_of(states)
            info["action_masks"] = {agent: mask.clone() for agent, mask in self.action_masks.items()}

    def _draw(self, k: int) -> th.Tensor:
        return self._pool[th.randint(len(self._pool), (k,), generator=self.generator)]

    def _observe(self, states: th.Tensor) -> dict[str, th.Tensor]:
        if self.indices is not None:
            return {agent: states[:, idx] for agent, idx in self.indices.items()}
        return self.dynamics.projection.predict(states)

    def _terminal(self, states: th.Tensor) -> th.Tensor:
        if self.is_terminal is None:
            return self.dynamics.is_terminal(states)
        flags = np.asarray(self.is_terminal(states.numpy()))
        if flags.shape != (len(states),):
            raise ValueError(
                f"env.is_terminal returned shape {flags.shape} for {len(states)} states; expected ({len(states)},)"
            )
        return th.as_tensor(flags.astype(bool))

    def _count(self, done: th.Tensor, *flags: th.Tensor) -> None:
        self.counts["steps"] += self.num_envs
        self.counts["episodes"] += int(done.sum())
        for name, flag in zip(COUNTERS[2:], flags):
            self.counts[name] += int(flag.sum())


class ModelParallelEnv(ParallelEnv):
    """The twin as a PettingZoo ``ParallelEnv``: same agents and spaces as ``env``, one trajectory.

    ``reset(seed, options={"state": s})`` starts from the global state ``s`` instead of a buffer
    state. Built on a one-row :class:`BatchedModelEnv` (so it follows exactly the same rules and, for
    the same seed and actions, the same trajectory); infos carry each step's ``disagreement``,
    ``cut_by_disagreement``, ``non_finite`` and ``clipped``, and on a masked twin every agent's
    ``action_mask`` (int8 (A,), 1 = allowed) for the returned state (reset and step).
    """

    metadata = {"name": "model_twin", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        env: Any,
        dynamics: DynamicsEnsemble,
        buffer: ReplayBuffer,
        horizon: int = 10,
        start_window: int | None = None,
        sample: bool = True,
        max_disagreement: float | None = None,
        clip_margin: float = 0.1,
        seed: int | None = None,
        mask_model: MaskClassifier | None = None,
    ) -> None:
        dtype = th.float64 if np.dtype(env.state_space.dtype) == np.float64 else th.float32
        self.batched = BatchedModelEnv(
            env, dynamics, buffer, horizon=horizon, batch_size=1, start_window=start_window, sample=sample,
            max_disagreement=max_disagreement, clip_margin=clip_margin, dtype=dtype, seed=seed,
            mask_model=mask_model,
        )  # fmt: skip
        self.possible_agents = list(self.batched.possible_agents)
        self.agents: list[str] = []
        self.state_space = env.state_space
        self.metadata = {
            **self.metadata,
            "name": f"model_twin({getattr(env, 'metadata', {}).get('name', type(env).__name__)})",
        }
        self._state: np.ndarray | None = None
        # the next episode's first obs and masks, drawn by the batched env in the step that ended the last one
        self._pending: dict[str, th.Tensor] | None = None
        self._pending_masks: dict[str, th.Tensor] | None = None

    @property
    def counts(self) -> dict[str, int]:
        return self.batched.counts

    def observation_space(self, agent: str) -> spaces.Space:
        return self.batched.observation_space(agent)

    def action_space(self, agent: str) -> spaces.Space:
        return self.batched.action_space(agent)

    def state(self) -> np.ndarray:
        if self._state is None:
            raise RuntimeError("call reset() before state()")
        return self._state.copy()

    def reset(self, seed: int | None = None, options: dict | None = None):
        start = (options or {}).get("state")
        if start is None and seed is None and self._pending is not None:
            obs, masks = self._pending, self._pending_masks
        else:
            start = None if start is None else np.asarray(start)[None]
            obs, _ = self.batched.reset(seed=seed, start_states=start)
            masks = self.batched.action_masks
        self._pending = self._pending_masks = None
        self._state = self._numpy_state()
        self.agents = list(self.possible_agents)
        infos: dict[str, dict[str, Any]] = {agent: {} for agent in self.agents}
        self._add_masks(infos, masks)
        return self._numpy_obs(obs), infos

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise ValueError("step() called on a finished model episode; call reset() first")
        checked = check_actions(actions, self.possible_agents, {a: self.action_space(a) for a in self.possible_agents})
        obs, rewards, terminated, truncated, info = self.batched.step({a: v[None] for a, v in checked.items()})
        self._state = info["final_state"][0].numpy().astype(self.state_space.dtype)
        agents, masks = self.agents, self.batched.action_masks
        if bool(info["done"][0]):
            self._pending, self._pending_masks, self.agents = obs, masks, []
            masks = self.batched.masks_of(info["final_state"]) if self.batched.masked else None
        step_info = {
            key: info[key][0].item() for key in ("disagreement", "cut_by_disagreement", "non_finite", "clipped")
        }
        infos = {agent: dict(step_info) for agent in agents}
        self._add_masks(infos, masks)
        return (
            self._numpy_obs(info["final_obs"]),
            {agent: float(rewards[0]) for agent in agents},
            {agent: bool(terminated[0]) for agent in agents},
            {agent: bool(truncated[0]) for agent in agents},
            infos,
        )

    @staticmethod
    def _add_masks(infos: dict[str, dict[str, Any]], masks: dict[str, th.Tensor] | None) -> None:
        """Put each agent's one-row mask into its info as ``action_mask`` (int8, 1 = allowed)."""
        if masks is not None:
            for agent, info in infos.items():
                info["action_mask"] = masks[agent][0].numpy().astype(np.int8)

    def _numpy_state(self) -> np.ndarray:
        return self.batched.state()[0].numpy().astype(self.state_space.dtype)

    def _numpy_obs(self, obs: dict[str, th.Tensor]) -> dict[str, np.ndarray]:
        return {a: value[0].numpy().astype(self.observation_space(a).dtype) for a, value in obs.items()}


def _gather_indices(signature: EnvSignature, obs_indices: Any) -> dict[str, th.Tensor]:
    """Check and convert the env's ``obs_indices(agent)`` arrays."""
    indices = {}
    for agent, dim in zip(signature.agents, signature.obs_dims):
        idx = np.asarray(obs_indices(agent), np.int64)
        if idx.shape != (dim,) or idx.size and (idx.min() < 0 or idx.max() >= signature.state_dim):
            raise ValueError(
                f"env.obs_indices({agent!r}) must be {dim} indices into a state of size "
                f"{signature.state_dim}, got {idx.tolist()}"
            )
        indices[agent] = th.as_tensor(idx)
    return indices
