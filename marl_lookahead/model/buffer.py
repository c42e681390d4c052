"""A bounded FIFO replay buffer of real multi-agent transitions.

Every row holds the global state ``s``, each agent's observation, each agent's action, the shared
reward, the next global state ``s'``, each agent's next observation and the terminated / truncated
flags; a buffer built with ``masks=True`` (envs with action masks, Discrete actions only) also holds
each agent's action mask in force at ``s`` (the mask the action was chosen under), so that
``(s, mask)`` rows can train a mask classifier (:class:`marl_lookahead.model.masks.MaskClassifier`).
Floats are stored as float32, Discrete actions as int64, masks as bool. Rows are addressed in arrival order
(0 = oldest kept), so sampling, saving and loading do not depend on where the ring currently wraps.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from marl_lookahead.model.signature import EnvSignature
from marl_lookahead.validation import check_positive


@dataclass
class Transitions:
    """A batch of ``n`` transitions; per-agent fields are dicts ``{agent: array}``.

    Shapes: state / next_state (n, S); obs / next_obs[agent] (n, o_i); actions[agent] (n, d_i) for Box,
    (n,) for Discrete; reward, terminated, truncated (n,); masks[agent] (n, A) bool, the action masks
    at ``state`` (None when the buffer stores no masks).
    """

    state: np.ndarray
    obs: dict[str, np.ndarray]
    actions: dict[str, np.ndarray]
    reward: np.ndarray
    next_state: np.ndarray
    next_obs: dict[str, np.ndarray]
    terminated: np.ndarray
    truncated: np.ndarray
    masks: dict[str, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.reward)


class ReplayBuffer:
    """Holds the newest ``capacity`` transitions of one env (identified by its :class:`EnvSignature`);
    with ``masks=True`` also every agent's action mask (all agents need Discrete actions)."""

    def __init__(self, signature: EnvSignature, capacity: int, masks: bool = False) -> None:
        check_positive("capacity", capacity, integer=True)
        boxes = [a for a, spec in zip(signature.agents, signature.actions) if spec.kind != "discrete"]
        if masks and boxes:
            raise ValueError(f"masks=True needs Discrete actions for every agent; {boxes} have Box actions")
        self.signature, self.has_masks = signature, bool(masks)
        self.capacity = int(capacity)
        self._size = 0
        self._next = 0  # ring position of the next write
        n, s = self.capacity, signature.state_dim
        self._state = np.zeros((n, s), np.float32)
        self._next_state = np.zeros((n, s), np.float32)
        self._obs = {a: np.zeros((n, d), np.float32) for a, d in zip(signature.agents, signature.obs_dims)}
        self._next_obs = {a: np.zeros((n, d), np.float32) for a, d in zip(signature.agents, signature.obs_dims)}
        self._actions = {
            a: np.zeros((n, spec.dim), np.float32) if spec.kind == "box" else np.zeros(n, np.int64)
            for a, spec in zip(signature.agents, signature.actions)
        }
        self._reward = np.zeros(n, np.float32)
        self._terminated = np.zeros(n, bool)
        self._truncated = np.zeros(n, bool)
        self._masks = (
            {a: np.zeros((n, spec.dim), bool) for a, spec in zip(signature.agents, signature.actions)}
            if masks
            else None
        )

    @classmethod
    def for_env(cls, env: Any, capacity: int, masks: bool = False) -> ReplayBuffer:
        """An empty buffer for the spaces of ``env`` (a ParallelEnv with ``state_space``); ``masks``:
        also store action masks (for envs that give them)."""
        return cls(EnvSignature.from_env(env), capacity, masks)

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        state: Any,
        obs: Mapping[str, Any],
        actions: Mapping[str, Any],
        reward: float,
        next_state: Any,
        next_obs: Mapping[str, Any],
        terminated: bool,
        truncated: bool,
        masks: Mapping[str, Any] | None = None,
    ) -> None:
        """Append one transition (unbatched arrays, see :class:`Transitions` without the leading n)."""
        self.add_batch(
            np.asarray(state)[None],
            {a: np.asarray(v)[None] for a, v in obs.items()},
            {a: np.asarray(v)[None] for a, v in actions.items()},
            np.asarray([reward]),
            np.asarray(next_state)[None],
            {a: np.asarray(v)[None] for a, v in next_obs.items()},
            np.asarray([terminated]),
            np.asarray([truncated]),
            None if masks is None else {a: np.asarray(v)[None] for a, v in masks.items()},
        )

    def add_batch(
        self,
        states: Any,
        obs: Mapping[str, Any],
        actions: Mapping[str, Any],
        rewards: Any,
        next_states: Any,
        next_obs: Mapping[str, Any],
        terminated: Any,
        truncated: Any,
        masks: Mapping[str, Any] | None = None,
    ) -> None:
        """Append ``n`` transitions (numpy arrays or CPU tensors, shapes as in :class:`Transitions`);
        ``masks`` ``{agent: (n, A)}`` is required exactly when the buffer stores masks.

        For vectorized data, ``next_states`` / ``next_obs`` of an episode that just ended must be its
        final state / obs (``info["final_state"]`` / ``info["final_obs"]`` of ``VecParallelEnv``).
        """
        sig = self.signature
        rewards = np.asarray(rewards, np.float32).reshape(-1)
        n = len(rewards)
        rows = {
            "states": _rows(states, (n, sig.state_dim), "states"),
            "next_states": _rows(next_states, (n, sig.state_dim), "next_states"),
            "terminated": _rows(terminated, (n,), "terminated").astype(bool),
            "truncated": _rows(truncated, (n,), "truncated").astype(bool),
        }
        per_agent = {}
        if (masks is None) == self.has_masks:
            raise ValueError(
                f"this buffer {'stores' if self.has_masks else 'stores no'} action masks; "
                f"pass masks={'{agent: (n, A) bool}' if self.has_masks else 'None'}"
            )
        named = [("obs", obs), ("next_obs", next_obs), ("actions", actions)]
        for name, value in named + ([("masks", masks)] if self.has_masks else []):
            if set(value) != set(sig.agents):
                raise ValueError(f"{name} must have one entry per agent {list(sig.agents)}, got {sorted(value)}")
        for agent, dim, spec in zip(sig.agents, sig.obs_dims, sig.actions):
            per_agent[agent] = (
                _rows(obs[agent], (n, dim), f"obs[{agent!r}]"),
                _rows(next_obs[agent], (n, dim), f"next_obs[{agent!r}]"),
                _rows(actions[agent], (n, spec.dim) if spec.kind == "box" else (n,), f"actions[{agent!r}]"),
            )
        mask_rows = {}
        if self.has_masks:
            for agent, spec in zip(sig.agents, sig.actions):
                mask_rows[agent] = _rows(masks[agent], (n, spec.dim), f"masks[{agent!r}]").astype(bool)
        keep = slice(max(0, n - self.capacity), n)  # more rows than capacity: only the newest fit
        where = (self._next + np.arange(keep.stop - keep.start)) % self.capacity
        self._state[where] = rows["states"][keep]
        self._next_state[where] = rows["next_states"][keep]
        self._reward[where] = rewards[keep]
        self._terminated[where] = rows["terminated"][keep]
        self._truncated[where] = rows["truncated"][keep]
        for agent, (o, o_next, a) in per_agent.items():
            self._obs[agent][where] = o[keep]
            self._next_obs[agent][where] = o_next[keep]
            self._actions[agent][where] = a[keep]
        for agent, mask in mask_rows.items():
            self._masks[agent][where] = mask[keep]
        self._next = int((self._next + len(where)) % self.capacity)
        self._size = min(self.capacity, self._size + len(where))

    def get(self, indices: Any) -> Transitions:
        """Rows by arrival-order index (0 = oldest kept, ``len - 1`` = newest); copies."""
        ring = self._ring(indices)
        return Transitions(
            self._state[ring],
            {a: v[ring] for a, v in self._obs.items()},
            {a: v[ring] for a, v in self._actions.items()},
            self._reward[ring],
            self._next_state[ring],
            {a: v[ring] for a, v in self._next_obs.items()},
            self._terminated[ring],
            self._truncated[ring],
            None if self._masks is None else {a: v[ring] for a, v in self._masks.items()},
        )

    def recent_states(self, n: int) -> np.ndarray:
        """Global states ``s`` of the newest ``min(n, len)`` transitions, oldest first: (n, S)."""
        return self._state[self._ring(np.arange(max(0, self._size - int(n)), self._size))]

    def _ring(self, indices: Any) -> np.ndarray:
        """Storage positions of arrival-order indices (negative ones count from the newest)."""
        indices = np.asarray(indices, np.int64)
        if self._size == 0:
            raise ValueError("the replay buffer is empty; add or collect transitions first")
        if indices.size and (indices.min() < -self._size or indices.max() >= self._size):
            raise IndexError(
                f"buffer indices must lie in [-{self._size}, {self._size}), got {indices.min()}..{indices.max()}"
            )
        return (self._next - self._size + indices % self._size) % self.capacity

    def all(self) -> Transitions:
        """Every stored transition, oldest first."""
        return self.get(np.arange(self._size))

    def recent(self, n: int) -> Transitions:
        """The newest ``min(n, len)`` transitions, oldest first."""
        return self.get(np.arange(max(0, self._size - int(n)), self._size))

    def sample(self, n: int, rng: np.random.Generator | int | None = None, window: int | None = None) -> Transitions:
        """``n`` transitions drawn uniformly with replacement, from the newest ``window`` (all if None)."""
        if self._size == 0:
            raise ValueError("the replay buffer is empty; add or collect transitions first")
        oldest = 0 if window is None else max(0, self._size - int(window))
        return self.get(np.random.default_rng(rng).integers(oldest, self._size, size=int(n)))

    def save(self, path: str | os.PathLike) -> None:
        """Write the stored transitions (oldest first), the capacity and the signature to an npz file."""
        data = self.all() if self._size else None
        meta = {"capacity": self.capacity, "signature": self.signature.to_dict(), "masks": self.has_masks}
        arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(meta))}
        if data is not None:
            arrays.update(
                state=data.state,
                next_state=data.next_state,
                reward=data.reward,
                terminated=data.terminated,
                truncated=data.truncated,
            )
            for i, agent in enumerate(self.signature.agents):
                arrays[f"obs_{i}"] = data.obs[agent]
                arrays[f"next_obs_{i}"] = data.next_obs[agent]
                arrays[f"actions_{i}"] = data.actions[agent]
                if data.masks is not None:
                    arrays[f"masks_{i}"] = data.masks[agent]
        with open(path, "wb") as file:
            np.savez(file, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ReplayBuffer:
        """Read a buffer written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            signature = EnvSignature.from_dict(meta["signature"])
            buffer = cls(signature, meta["capacity"], meta.get("masks", False))
            if "reward" in data:
                agents = buffer.signature.agents
                masks = {a: data[f"masks_{i}"] for i, a in enumerate(agents)} if buffer.has_masks else None
                buffer.add_batch(
                    data["state"],
                    {a: data[f"obs_{i}"] for i, a in enumerate(agents)},
                    {a: data[f"actions_{i}"] for i, a in enumerate(agents)},
                    data["reward"],
                    data["next_state"],
                    {a: data[f"next_obs_{i}"] for i, a in enumerate(agents)},
                    data["terminated"],
                    data["truncated"],
                    masks,
                )
        return buffer

    def collect(
        self,
        env: Any,
        policy: Mapping[str, Any] | None = None,
        steps: int = 1000,
        seed: int | None = None,
    ) -> list[float]:
        """Step ``env`` for ``steps`` joint actions and add every transition.

        Returns the returns of the episodes that finished.

        ``policy`` None samples uniform random actions (the action spaces are seeded from ``seed``);
        otherwise it is ``{agent: model}`` with SB3-style ``model.predict(obs, deterministic=False)``.
        Box actions are clipped to their bounds before stepping (the stored action is what the env ran).
        A buffer that stores masks reads ``infos[agent]["action_mask"]`` and samples under it (random
        actions: among the allowed ones; models: ``predict(obs, action_masks=mask)``, MaskablePPO).
        """
        EnvSignature.from_env(env).require_same(self.signature, "this buffer", "the env")
        agents = self.signature.agents
        if policy is not None and set(policy) != set(agents):
            raise ValueError(f"policy must map every agent {list(agents)} to a model, got {sorted(policy)}")
        if seed is not None:
            for i, agent in enumerate(agents):
                env.action_space(agent).seed(seed + 1 + i)
        obs, infos = env.reset(seed=seed)
        state, episode_return, returns = env.state(), 0.0, []
        for _ in range(int(steps)):
            masks = self._masks_of(infos)
            actions = {agent: self._act(env, policy, agent, obs[agent], masks) for agent in agents}
            next_obs, rewards, terminations, truncations, infos = env.step(actions)
            next_state = env.state()
            terminated, truncated = any(terminations.values()), any(truncations.values())
            reward = float(rewards[agents[0]])
            self.add(state, obs, actions, reward, next_state, next_obs, terminated, truncated, masks)
            episode_return += reward
            if terminated or truncated or not env.agents:
                returns.append(episode_return)
                episode_return = 0.0
                next_obs, infos = env.reset()
                next_state = env.state()
            obs, state = next_obs, next_state
        return returns

    def _masks_of(self, infos: Mapping[str, Mapping[str, Any]]) -> dict[str, np.ndarray] | None:
        """Each agent's ``infos[agent]["action_mask"]`` as bool, when this buffer stores masks."""
        if not self.has_masks:
            return None
        missing = [agent for agent in self.signature.agents if "action_mask" not in infos.get(agent, {})]
        if missing:
            raise ValueError(f"this buffer stores action masks but the env gave none for {missing}")
        return {agent: np.asarray(infos[agent]["action_mask"], bool) for agent in self.signature.agents}

    @staticmethod
    def _act(
        env: Any,
        policy: Mapping[str, Any] | None,
        agent: str,
        obs: np.ndarray,
        masks: Mapping[str, np.ndarray] | None,
    ) -> np.ndarray:
        space = env.action_space(agent)
        if masks is None:
            action = space.sample() if policy is None else policy[agent].predict(obs, deterministic=False)[0]
        elif policy is None:
            action = space.sample(mask=masks[agent].astype(np.int8))
        else:
            action = policy[agent].predict(obs, deterministic=False, action_masks=masks[agent])[0]
        if hasattr(space, "low"):
            action = np.clip(action, space.low, space.high).astype(space.dtype)
        return np.asarray(action)


def _rows(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """``value`` as a numpy array of exactly ``shape`` (torch CPU tensors are accepted)."""
    array = value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    return array
