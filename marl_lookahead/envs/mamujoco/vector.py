"""The native MA-MuJoCo vector env: ``B`` copies' physics stepped in one call, everything else batched;
see :class:`MaMuJoCoVecEnv`."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from marl_lookahead.envs.checks import ON_NON_FINITE, NonFiniteChecks, batch_actions, cut_episodes
from marl_lookahead.envs.mamujoco.env import MaMuJoCoEnv
from marl_lookahead.envs.mamujoco.quantities import QuantityReader, as_slice, dense_tendon_jacobian
from marl_lookahead.envs.mamujoco.rewards import batched_robot
from marl_lookahead.validation import check_positive


class MaMuJoCoVecEnv(NonFiniteChecks):
    """``n_envs`` MA-MuJoCo copies with the duck type of :class:`marl_lookahead.VecParallelEnv`.

    Every number equals the ``"sync"`` backend's bit for bit (observations, states, rewards,
    terminations, truncations, final obs/state, the batched infos ``info["team"]`` /
    ``info["final_info"]`` and their masks, the reset noise of copy ``i`` seeded ``seed + i``), but a
    step is one pass: the joint actions of all copies are checked, ordered and clipped as ``(B, nu)``
    arrays; each copy's ``MjData`` gets its controls and ``mj_step(model, data, frame_skip)`` +
    ``mj_rnePostConstraint`` (a plain loop, or ``n_threads`` worker threads: MuJoCo releases the GIL);
    the fields the state and reward need are copied into ``(B, size)`` arrays; the state is one
    vectorized read of its quantities ``(B, S)``, each agent's observation one gather
    ``(B, S) -> (B, obs_i)``; rewards, terminations and infos are Gymnasium v5's formulas on those
    arrays (:mod:`marl_lookahead.envs.mamujoco.rewards`: norms and Humanoid's centre of mass stay per
    copy). Episodes auto-reset in the step that ends them (Gymnasium's reset of that copy).

    Infos of reset(): ``team``, ``_team``, ``state``, ``non_finite``; of step() also ``final_obs``,
    ``final_state``, ``done``, ``episode_success`` (NaN: MA-MuJoCo reports no success) and, where an
    episode ended, ``final_info`` / ``_final_info`` / ``_final_obs``, as the sync backend gives them.

    ``on_non_finite`` and the action checks work as in ``VecParallelEnv`` (out-of-range actions are
    clipped and counted per copy in :attr:`clipped_steps`). Snapshots (:meth:`get_env_states`) are the
    same dicts as :meth:`MaMuJoCoEnv.get_env_state`, so they move between this env, the sync backend and
    single envs. ``env_kwargs`` are :class:`MaMuJoCoEnv`'s (``agent_obsk``, ``obs_mode``, gym kwargs...).
    """

    backend = "native"
    has_action_masks = False

    def __init__(
        self,
        n_envs: int,
        scenario: str,
        agent_conf: str | None = None,
        seed: int | None = None,
        *,
        on_non_finite: str = "ignore",
        n_threads: int = 1,
        **env_kwargs: Any,
    ) -> None:
        check_positive("n_envs", n_envs, integer=True)
        if on_non_finite not in ON_NON_FINITE:
            raise ValueError(f"on_non_finite must be one of {ON_NON_FINITE}, got {on_non_finite!r}")
        check_positive("n_threads", n_threads, integer=True)  # 1: step the copies in this thread
        self.envs = [MaMuJoCoEnv(scenario, agent_conf, **env_kwargs) for _ in range(int(n_envs))]
        probe = self.envs[0]
        self.layout = layout = probe.layout  # the same robot in every copy: one model, one split
        self.robot = batched_robot(probe.single_agent_env)
        self.possible_agents = list(probe.possible_agents)
        self._observation_spaces = dict(probe.observation_spaces)
        self._action_spaces = dict(probe.action_spaces)
        self.state_space = probe.state_space
        self.num_envs, self.on_non_finite, self.non_finite_count = int(n_envs), on_non_finite, 0
        self.max_episode_steps, self._seed = probe.max_episode_steps, seed
        self.clipped_steps = np.zeros(self.num_envs, dtype=np.int64)
        self._state_reader = QuantityReader(probe.state_quantities)
        names = list(dict.fromkeys(self._state_reader.fields + list(self.robot.fields)))
        datas = [env.single_agent_env.data for env in self.envs]
        # views of every copy's MjData fields (MuJoCo keeps their memory for the data's lifetime)
        self._views_by_field = {n: [getattr(d, n).reshape(-1) for d in datas] for n in names if n != "ten_J"}
        self._dense_tendon_jacobian = "ten_J" in names
        self._fields = {n: np.zeros((self.num_envs, self._field_size(n))) for n in names}
        self._datas, self._ctrls = datas, [d.ctrl for d in datas]
        self._act_index = {agent: as_slice(index.tolist()) for agent, index in layout.act_index.items()}
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._state: np.ndarray | None = None
        self.n_threads = int(n_threads)
        bounds = np.linspace(0, self.num_envs, min(self.n_threads, self.num_envs) + 1).astype(int)
        self._chunks = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]  # copies per thread
        self._pool = ThreadPoolExecutor(len(self._chunks)) if len(self._chunks) > 1 else None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    # ------------------------------------------------------------------ PettingZoo-style API
    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset every copy; copy ``i`` is seeded with ``seed + i`` (default: the constructor's seed)."""
        seed = self._seed if seed is None else seed
        infos = [self._reset_copy(i, None if seed is None else seed + i) for i in range(self.num_envs)]
        obs, state = self._observations(self._state), self._state.copy()
        bad = self._non_finite(obs, state)
        mask = self._count(bad)
        if bad and self.on_non_finite != "ignore":
            self._raise_non_finite(bad, "reset")
        return obs, {
            **_batched({}, np.zeros(self.num_envs, bool), dict(enumerate(infos)), self.num_envs),
            "state": state,
            "non_finite": mask,
        }

    def step(self, actions: dict[str, np.ndarray]):
        if self._state is None:
            raise ValueError("MaMuJoCoVecEnv.step called before reset()")
        joint = self._joint_actions(actions)
        before = self.robot.before(self._fields)
        self._step_physics(joint)
        state = self._state_reader.read_batch(self._fields)
        rewards, terminated, step_info = self.robot.after(before, self._fields, joint)
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        done = terminated | truncated
        final_obs, final_state = self._observations(state), state
        self._state = state.copy()
        ended = done.any()
        reset_infos = {int(i): self._reset_copy(int(i)) for i in np.flatnonzero(done)} if ended else {}
        obs, state = self._observations(self._state), self._state.copy()  # new gathers: own arrays
        # observations are gathers of the state (plus one-hot ids): a finite state means finite ones
        finite = (
            np.isfinite(rewards).all()
            and np.isfinite(final_state).all()
            and (not reset_infos or np.isfinite(state).all())
        )
        bad = {} if finite else self._non_finite(obs, state, (rewards, final_obs, final_state, done))
        mask = self._count(bad) if bad else np.zeros(self.num_envs, dtype=bool)
        if bad and self.on_non_finite == "raise":
            self._raise_non_finite(bad, "step")
        info = _batched(step_info, done, reset_infos, self.num_envs)
        if ended:
            final = {"team": _masked(step_info, done), "_team": done.copy()}
            info.update(final_info=final, _final_info=done.copy(), _final_obs=done.copy())
        if bad and self.on_non_finite == "reset":
            for i in np.flatnonzero(mask):
                self._reset_copy(int(i))
            obs, state = self._observations(self._state), self._state.copy()
            still = {i: w for i, w in self._non_finite(obs, state).items() if mask[i]}
            if still:
                self._raise_non_finite(still, "reset")
            done = cut_episodes(mask, rewards, final_obs, final_state, terminated, truncated)
        info.update(
            state=state,
            final_obs=final_obs,
            final_state=final_state,
            done=done,
            non_finite=mask,
            episode_success=np.full(self.num_envs, np.nan),
        )
        return obs, rewards, terminated, truncated, info

    def get_env_states(self) -> list[dict[str, Any]]:
        """One snapshot per copy (:meth:`MaMuJoCoEnv.get_env_state`: physics, RNG, episode clock)."""
        if self._state is None:
            raise ValueError("MaMuJoCoVecEnv.get_env_states called before reset()")
        snapshots = []
        for i, env in enumerate(self.envs):  # the copy's physics and RNG; its state and clock are here
            snapshot = env.get_env_state()
            snapshot.update(state=self._state[i].tolist(), t=int(self._t[i]))
            snapshots.append(snapshot)
        return snapshots

    def set_env_states(self, snapshots: list[dict[str, Any]]) -> None:
        """Restore the copies from snapshots of copies mid-episode (this env's, the sync backend's or
        single envs')."""
        if len(snapshots) != self.num_envs:
            raise ValueError(f"snapshots must hold one entry per env ({self.num_envs}), got {len(snapshots)}")
        ended = [i for i, snapshot in enumerate(snapshots) if not snapshot.get("running", False)]
        if ended:
            raise ValueError(
                f"snapshots {ended} are of envs between episodes; a vector env restores copies mid-episode only"
            )
        if self._state is None:
            self._state = np.zeros((self.num_envs, *self.state_space.shape))
        for i, (env, snapshot) in enumerate(zip(self.envs, snapshots)):
            env.set_env_state(snapshot)
            self._state[i], self._t[i] = env.state(), int(snapshot["t"])
            self._read_copy(i)

    def render(self) -> tuple:
        return tuple(env.render() for env in self.envs)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        for env in self.envs:
            env.close()

    def __enter__(self) -> MaMuJoCoVecEnv:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _field_size(self, name: str) -> int:
        if name == "ten_J":
            return self.layout.model.ntendon * self.layout.model.nv
        return self._views_by_field[name][0].size

    def _joint_actions(self, actions: Any) -> np.ndarray:
        """``(B, nu)`` float64 single-agent actions, clipped to the actuator ranges, as
        :meth:`MaMuJoCoEnv.step` makes them (``ValueError`` for malformed or non-finite actions)."""
        checked = batch_actions(actions, self.possible_agents, self._action_spaces, self.num_envs)
        low, high = self.layout.action_low, self.layout.action_high
        joint = np.empty((self.num_envs, low.size))  # C order: row sums round as the single env's
        for agent, columns in self._act_index.items():
            joint[:, columns] = checked[agent]
        clipped = np.minimum(np.maximum(joint, low), high)  # np.clip's values, fewer calls
        self.clipped_steps += (clipped != joint).any(axis=1)
        return clipped

    def _step_physics(self, joint: np.ndarray) -> None:
        """Gymnasium's ``do_simulation`` for every copy, then all copies' fields into the batch arrays."""
        if self._pool is None:
            self._step_copies(slice(None), joint)
        else:
            list(self._pool.map(self._step_copies, self._chunks, [joint] * len(self._chunks)))
        for name, views in self._views_by_field.items():  # one C-level copy per field
            np.concatenate(views, out=self._fields[name].reshape(-1))
        if self._dense_tendon_jacobian:
            for i in range(self.num_envs):
                self._read_tendon_jacobian(i)

    def _step_copies(self, copies: slice, joint: np.ndarray) -> None:
        model, n = self.layout.model, self.layout.frame_skip
        for ctrl, data, row in zip(self._ctrls[copies], self._datas[copies], joint[copies]):
            ctrl[:] = row
            mujoco.mj_step(model, data, nstep=n)
            mujoco.mj_rnePostConstraint(model, data)

    def _read_copy(self, i: int) -> None:
        for name, views in self._views_by_field.items():
            self._fields[name][i] = views[i]
        if self._dense_tendon_jacobian:
            self._read_tendon_jacobian(i)

    def _read_tendon_jacobian(self, i: int) -> None:
        self._fields["ten_J"][i] = dense_tendon_jacobian(self.layout.model, self._datas[i]).reshape(-1)

    def _reset_copy(self, i: int, seed: int | None = None) -> dict[str, Any]:
        """Gymnasium's reset of copy ``i`` (its own RNG unless ``seed``); its state goes into the batch."""
        env = self.envs[i]
        _, infos = env.reset(seed=seed)
        if self._state is None:
            self._state = np.zeros((self.num_envs, *self.state_space.shape))
        self._state[i], self._t[i] = env.state(), 0
        self._read_copy(i)
        return infos[self.possible_agents[0]]

    def _observations(self, state: np.ndarray) -> dict[str, np.ndarray]:
        if self.layout.onehots is not None:
            return {
                a: np.concatenate((state, np.broadcast_to(h, (len(state), h.size))), axis=1)
                for a, h in self.layout.onehots.items()
            }
        return {agent: state.take(index, axis=1) for agent, index in self.layout.obs_index.items()}  # C order


def _masked(values: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, np.ndarray]:
    """``{key: values in rows, 0 elsewhere, "_key": rows}``: gymnasium's batched info of those rows
    (no keys when no row is selected)."""
    out = {}
    if not rows.any():
        return out
    every = rows.all()
    for key, value in values.items():
        if every:
            out[key] = np.ascontiguousarray(value)
        else:
            out[key] = np.where(rows.reshape(-1, *[1] * (value.ndim - 1)), value, 0).astype(value.dtype)
        out[f"_{key}"] = rows.copy()
    return out


def _batched(
    step_info: dict[str, np.ndarray], done: np.ndarray, reset_infos: dict[int, dict[str, Any]], n: int
) -> dict[str, Any]:
    """``{"team": ..., "_team": all True}`` as gymnasium's same-step autoreset batches a shared info:
    the step's info where no episode ended, the new episode's reset info where one did."""
    team = _masked(step_info, ~done)
    for i, info in reset_infos.items():
        for key, value in info.items():
            if key not in team:
                team[key] = np.zeros((n, *np.shape(value)), dtype=np.asarray(value).dtype)
                team[f"_{key}"] = np.zeros(n, dtype=bool)
            team[key][i], team[f"_{key}"][i] = value, True
    return {"team": team, "_team": np.ones(n, dtype=bool)}
