"""The native SMAX vector env: all copies step in one jitted, vmapped call; see :class:`SMAXVecEnv`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from marl_lookahead.envs.checks import ON_NON_FINITE, NonFiniteChecks, batch_action
from marl_lookahead.envs.smax.core import MAX_SEED, View, check_seed
from marl_lookahead.envs.smax.env import SMAXEnv
from marl_lookahead.validation import check_positive


class SMAXVecEnv(NonFiniteChecks):
    """``n_envs`` SMAX battles with the duck type of :class:`marl_lookahead.VecParallelEnv`.

    Shapes: observations ``{agent: (n, O)}`` float32, actions ``{agent: (n,)}`` ints, rewards (float64)
    / terminated / truncated ``(n,)``, states ``(n, S)``. Each copy is an :class:`SMAXEnv` run inside
    one ``jax.vmap``: copy ``i`` reset with seed ``s`` gives exactly the numbers of ``SMAXEnv`` reset
    with ``s + i`` and fed the same actions. Episodes auto-reset inside the jitted step: the returned
    obs/state/masks are the new episode's, ``info["final_obs"]`` / ``info["final_state"]`` the ended
    episode's last ones (equal to the returned ones where nothing ended).

    Infos of reset() and step() (:attr:`has_action_masks` is True): ``state``, ``non_finite`` (bool
    ``(n,)``) and ``action_masks``
    ``{agent: (n, A) bool}`` (for the returned obs); of step() also ``final_obs``, ``final_state``,
    ``done`` and ``episode_success`` (float ``(n,)``: 1.0 the allies won, 0.0 they did not, NaN where
    no episode ended). Actions outside the current masks raise ``ValueError`` before any copy steps.

    ``on_non_finite`` works as in ``VecParallelEnv`` ("ignore", "reset" or "raise"; SMAX itself never
    produces NaN/inf). Snapshots (:meth:`get_env_states`) are exact and are the same dicts as
    :meth:`SMAXEnv.get_env_state`, so they move between this env and single envs.
    """

    backend = "native"
    has_action_masks = True

    def __init__(
        self,
        n_envs: int,
        map_name: str = "3m",
        seed: int | None = None,
        *,
        on_non_finite: str = "ignore",
        **options: Any,
    ) -> None:
        check_positive("n_envs", n_envs, integer=True)
        if on_non_finite not in ON_NON_FINITE:
            raise ValueError(f"on_non_finite must be one of {ON_NON_FINITE}, got {on_non_finite!r}")
        self._seed = None if seed is None else self._check_base_seed(seed, int(n_envs))
        probe = SMAXEnv(map_name, **options)
        self._core = probe._core
        self.map_name, self.max_steps = map_name, probe.max_steps
        self.possible_agents = list(probe.possible_agents)
        self._observation_spaces = {a: probe.observation_space(a) for a in self.possible_agents}
        self._action_spaces = {a: probe.action_space(a) for a in self.possible_agents}
        self.state_space = probe.state_space
        self.num_envs, self.on_non_finite, self.non_finite_count = int(n_envs), on_non_finite, 0
        self._keys = self._states = self._view = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset every copy; copy ``i`` is seeded with ``seed + i`` (default: the constructor's seed;
        neither: the copies go on with their own keys, or random ones before the first reset)."""
        seed = self._seed if seed is None else self._check_base_seed(seed, self.num_envs)
        if seed is None and self._keys is None:
            seed = int(np.random.default_rng().integers(MAX_SEED - self.num_envs))
        if seed is None:
            keys = self._keys
        else:
            keys = self._core.stack([self._core.key(seed + i) for i in range(self.num_envs)])
        self._keys, self._states, view = self._core.vreset(keys)
        self._view = View(*self._core.to_numpy(tuple(view)))
        obs, state = self._observations(self._view.obs), self._view.world_state
        bad = self._non_finite(obs, state)
        if bad and self.on_non_finite != "ignore":
            self._raise_non_finite(bad, "reset")
        return obs, {"state": state.copy(), "non_finite": self._count(bad), "action_masks": self._masks()}

    def step(self, actions: dict[str, np.ndarray]):
        if self._keys is None:
            raise ValueError("SMAXVecEnv.step called before reset()")
        joint = self._check_actions(actions)
        self._keys, self._states, buffer = self._core.vstep(self._keys, self._states, joint)
        step = self._core.unpack(np.array(buffer), final=True)
        self._view, terminated, truncated, success = step.view, step.terminated, step.truncated, step.success
        obs, state = self._observations(self._view.obs), self._view.world_state.copy()
        final_obs, final_state = self._observations(step.final_obs), step.final_world_state.copy()
        rewards = step.reward.astype(np.float64)
        done = terminated | truncated
        bad = self._non_finite(obs, state, (rewards, final_obs, final_state, done))
        mask = self._count(bad)
        if bad and self.on_non_finite == "raise":
            self._raise_non_finite(bad, "step")
        episode_success = np.where(done, success.astype(np.float64), np.nan)
        if bad and self.on_non_finite == "reset":
            obs, state = self._reset_copies(mask)
            for array in (rewards, final_state, *final_obs.values()):
                array[mask] = np.nan_to_num(array[mask], nan=0.0, posinf=0.0, neginf=0.0)
            terminated[mask], truncated[mask], episode_success[mask] = False, True, np.nan
            done = terminated | truncated
        info = {
            "state": state,
            "final_obs": final_obs,
            "final_state": final_state,
            "done": done,
            "non_finite": mask,
            "action_masks": self._masks(),
            "episode_success": episode_success,
        }
        return obs, rewards, terminated, truncated, info

    def get_env_states(self) -> list[dict[str, Any]]:
        """One snapshot per copy (jax key, jaxmarl state, view), as :meth:`SMAXEnv.get_env_state`."""
        if self._keys is None:
            raise ValueError("SMAXVecEnv.get_env_states called before reset()")
        keys, states = self._core.to_numpy((self._keys, self._states))
        per_copy = zip(self._core.unstack(keys, self.num_envs), self._core.unstack(states, self.num_envs))
        return [
            {"key": key, "state": state, "view": tuple(part[i].copy() for part in self._view), "needs_reset": False}
            for i, (key, state) in enumerate(per_copy)
        ]

    def set_env_states(self, snapshots: list[dict[str, Any]]) -> None:
        """Restore the copies from snapshots of copies mid-episode (this env's or single envs')."""
        if len(snapshots) != self.num_envs:
            raise ValueError(f"snapshots must hold one entry per env ({self.num_envs}), got {len(snapshots)}")
        ended = [i for i, snapshot in enumerate(snapshots) if snapshot.get("needs_reset", True)]
        if ended:
            raise ValueError(
                f"snapshots {ended} are of envs between episodes (needs_reset); a native "
                "vector env restores copies mid-episode only"
            )
        self._keys = self._core.to_jax(self._core.stack([s["key"] for s in snapshots]))
        self._states = self._core.to_jax(self._core.stack([s["state"] for s in snapshots]))
        self._view = View(*(np.stack([np.asarray(s["view"][k]) for s in snapshots]) for k in range(3)))

    def close(self) -> None:
        self._keys = self._states = self._view = None

    def __enter__(self) -> SMAXVecEnv:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ helpers
    def _observations(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """``{agent: (n, O)}`` from the joint observations ``(n, n_agents, O)``."""
        return {agent: np.ascontiguousarray(obs[:, i]) for i, agent in enumerate(self.possible_agents)}

    def _masks(self) -> dict[str, np.ndarray]:
        masks = self._view.masks
        return {agent: np.ascontiguousarray(masks[:, i]) for i, agent in enumerate(self.possible_agents)}

    @staticmethod
    def _check_base_seed(seed: Any, n: int) -> int:
        seed = check_seed(seed)
        if seed + n > MAX_SEED:
            raise ValueError(f"seed + n_envs must be at most 2**32 (copy i uses seed + i), got seed={seed}")
        return seed

    def _check_actions(self, actions: Any) -> np.ndarray:
        """The joint actions as int32 ``(n, n_agents)``; ``ValueError`` naming the agent, the env and what
        is allowed (the action space, then the current action mask)."""
        if not isinstance(actions, Mapping) or set(actions) != set(self.possible_agents):
            got = sorted(actions) if isinstance(actions, Mapping) else type(actions).__name__
            raise ValueError(f"actions must be a dict with exactly the keys {self.possible_agents}, got {got}")
        columns = []
        for i, agent in enumerate(self.possible_agents):
            column = batch_action(agent, actions[agent], self._action_spaces[agent], self.num_envs)
            allowed = self._view.masks[np.arange(self.num_envs), i, column]
            if not allowed.all():
                env = int(np.flatnonzero(~allowed)[0])
                raise ValueError(
                    f"actions[{agent!r}] in env {env} is {int(column[env])}, which is masked out; allowed "
                    f"actions: {np.flatnonzero(self._view.masks[env, i]).tolist()} (info['action_masks'])"
                )
            columns.append(column)
        return np.stack(columns, axis=1).astype(np.int32)

    def _reset_copies(self, mask: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Reset the copies in ``mask`` (new episodes from their own keys); the new obs and states."""
        self._keys, self._states, fresh = self._core.vreset_where(self._keys, self._states, mask)
        fresh = View(*self._core.to_numpy(tuple(fresh)))
        self._view = View(
            *(np.where(mask.reshape(-1, *[1] * (old.ndim - 1)), new, old) for new, old in zip(fresh, self._view))
        )
        obs, state = self._observations(self._view.obs), self._view.world_state.copy()
        still = {i: w for i, w in self._non_finite(obs, state).items() if mask[i]}
        if still:
            self._raise_non_finite(still, "reset")
        return obs, state
