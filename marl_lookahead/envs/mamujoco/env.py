"""Multi-agent MuJoCo as a PettingZoo ``ParallelEnv`` on the Gymnasium v5 envs.

Each agent actuates a group of joints; all agents get the env's reward. Observations are computed
once per step by gathering from :meth:`MaMuJoCoEnv.state` with index arrays built at construction.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_lookahead.envs.mamujoco import arguments
from marl_lookahead.envs.mamujoco.agent_layout import AgentLayout
from marl_lookahead.envs.mamujoco.graph import STANDARD_CATEGORIES, nodes_by_depth, observation_quantities
from marl_lookahead.envs.mamujoco.health import CompiledHealthRule, HealthRule
from marl_lookahead.envs.mamujoco.quantities import ModelIndex, Quantity, QuantityReader
from marl_lookahead.envs.mamujoco.scenarios import build_scenario
from marl_lookahead.envs.validation import check_actions
from marl_lookahead.validation import check_positive

OBS_MODES = ("local", "global")
RENDER_MODES = ("human", "rgb_array", "depth_array")
DEFAULT_GLOBAL_CATEGORIES = ("qpos", "qvel")


class MaMuJoCoEnv(ParallelEnv):
    """A Gymnasium v5 MuJoCo robot whose actuators are split among cooperating agents.

    Args:
        scenario: robot name, one of ``SCENARIOS`` (``"HalfCheetah"``, ``"Ant"``, ...).
        agent_conf: split of the joints, e.g. ``"2x3"``; ``"NxK"`` for the ManySegment robots.
        agent_obsk: graph distance ``k >= 0`` of the joints an agent observes besides its own.
        agent_factorization: custom split ``{"partition": [[joint, ...], ...], "edges": ...,
            "globals": ...}`` (labels are joint names), replacing ``agent_conf``'s.
        local_categories: categories observed per depth, e.g. ``[["qpos", "qvel"], ["qpos"]]``.
        global_categories: categories of the global (root) nodes, default ``("qpos", "qvel")``.
        obs_mode: ``"local"`` (the obsk observation of Gymnasium-Robotics ``mamujoco_v1``) or
            ``"global"`` (``state()`` followed by the agent's one-hot id).
        render_mode: None, ``"rgb_array"``, ``"depth_array"`` or ``"human"``.
        **gym_kwargs: passed to the single-agent env (``healthy_z_range=...`` etc.), plus
            ``max_episode_steps`` (default 1000), after which episodes are truncated.

    State: ``state()`` is the single-agent v5 observation (``base_state_size`` entries) followed by
    the raw quantities that the agents' observations or the termination rule need but that
    observation lacks (e.g. Walker2d's unclipped joint velocities, Hopper's unclipped velocities for
    its health check); ``state_quantities`` names every entry. So every local observation is an exact
    gather, ``observe(agent) == state()[obs_indices(agent)]``, and ``is_terminal`` is exact.
    Out-of-range actions are clipped to the actuator ranges (``clipped_steps`` counts such steps);
    missing agents, wrong shapes, non-numbers and NaN/inf raise ValueError.
    """

    metadata = {"name": "mamujoco_v0", "render_modes": list(RENDER_MODES), "is_parallelizable": True}

    def __init__(
        self,
        scenario: str,
        agent_conf: str | None,
        agent_obsk: int = 1,
        agent_factorization: dict[str, Any] | None = None,
        local_categories: list[list[str]] | None = None,
        global_categories: tuple[str, ...] | None = None,
        obs_mode: str = "local",
        render_mode: str | None = None,
        **gym_kwargs: Any,
    ):
        _check_choice("obs_mode", obs_mode, OBS_MODES)
        _check_choice("render_mode", render_mode, (None,) + RENDER_MODES)
        if type(agent_obsk) is not int or agent_obsk < 0:
            raise ValueError(f"agent_obsk must be an int >= 0 (graph distance), got {agent_obsk!r}")
        max_episode_steps = gym_kwargs.pop("max_episode_steps", None)
        spec = build_scenario(scenario, agent_conf, custom_partition=agent_factorization is not None)
        allowed = STANDARD_CATEGORIES + spec.extra_categories
        local = arguments.categories_by_depth(
            spec.local_categories if local_categories is None else local_categories, allowed, agent_obsk
        )
        global_ = arguments.category_list(
            DEFAULT_GLOBAL_CATEGORIES if global_categories is None else global_categories,
            allowed,
            "global_categories",
        )
        try:
            with _mujoco_warnings_as_python_warnings():
                base, default_steps = spec.make_env(render_mode=render_mode, **gym_kwargs)
        except TypeError as error:
            raise ValueError(f"invalid keyword arguments {sorted(gym_kwargs)} for {scenario}: {error}") from None
        max_episode_steps = default_steps if max_episode_steps is None else max_episode_steps
        check_positive("max_episode_steps", max_episode_steps, integer=True)

        index = ModelIndex(base.model)
        actuated = {node.label: index.actuator(node.joint) for node in spec.nodes}
        if agent_factorization is None:
            partition, edges = spec.partitions[agent_conf], spec.edges
            global_nodes = spec.globals
        else:
            partition, edges, global_labels = arguments.custom_factorization(agent_factorization, spec, actuated)
            global_nodes = tuple(node for node in spec.globals if node.label in global_labels)

        self.scenario, self.agent_conf, self.obs_mode, self.render_mode = scenario, agent_conf, obs_mode, render_mode
        self.metadata = {**self.metadata, "render_fps": base.metadata["render_fps"]}
        self.possible_agents = [f"agent_{i}" for i in range(len(partition))]
        self.agents: list[str] = []
        self.max_episode_steps = max_episode_steps
        self.clipped_steps = 0
        self.single_agent_env = base  # the unwrapped Gymnasium env that is stepped
        self._base, self._model, self._data = base, base.model, base.data
        self._t = 0
        act_index, low, high = self._setup_actions([[actuated[label] for label in labels] for labels in partition])

        wanted: dict[str, list[Quantity]] = {}
        if obs_mode == "local":
            nodes, order = {node.label: node for node in spec.nodes + spec.globals}, spec.node_order
            for agent, labels in zip(self.possible_agents, partition):
                depths = nodes_by_depth(labels, edges, agent_obsk, order)
                wanted[agent] = observation_quantities(
                    [[nodes[label] for label in depth] for depth in depths],
                    local,
                    global_nodes,
                    global_,
                    index,
                    spec.clips,
                )
        layout = spec.layout(base, index)
        rule = spec.rule(base, layout) if spec.rule is not None else None
        obs_index, onehots = self._setup_state(layout, wanted, rule)
        self.layout = AgentLayout(base.model, base.frame_skip, act_index, low, high, obs_index, onehots)
        self._state = self._current_state(base._get_obs())

    def _setup_actions(self, actuators: list[list[int]]) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Per-agent action spaces and the map from their concatenation to the joint action; returns
        each agent's indices in the joint action and its float64 bounds."""
        act_index = {agent: np.array(a, dtype=np.int64) for agent, a in zip(self.possible_agents, actuators)}
        order = np.concatenate(list(act_index.values()))
        self._unpermute = None if (order == np.arange(order.size)).all() else np.argsort(order)
        low, high = self._base.action_space.low, self._base.action_space.high
        self.action_spaces = {
            agent: spaces.Box(low[idx], high[idx], dtype=np.float32) for agent, idx in act_index.items()
        }
        self._act_shapes = [space.shape for space in self.action_spaces.values()]
        return act_index, low.astype(np.float64), high.astype(np.float64)

    def _setup_state(
        self, layout: list[Quantity], wanted: dict[str, list[Quantity]], rule: HealthRule | None
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray] | None]:
        """State = base observation + the wanted quantities it lacks; gathers, rule and spaces on it;
        returns each agent's observation indices and (global mode) one-hot ids."""
        columns: dict[Quantity, int] = {}
        for position, quantity in enumerate(layout):
            columns.setdefault(quantity, position)
        extras: list[Quantity] = []
        for quantity in [q for qs in wanted.values() for q in qs] + (rule.quantities if rule else []):
            if quantity not in columns:
                columns[quantity] = len(layout) + len(extras)
                extras.append(quantity)
        self.base_state_size = len(layout)
        self.state_quantities = tuple(layout) + tuple(extras)
        self.state_space = spaces.Box(-np.inf, np.inf, (len(self.state_quantities),), np.float64)
        self._extras = QuantityReader(extras) if extras else None
        self._rule = CompiledHealthRule(rule, columns) if rule is not None else None
        obs_index = {agent: np.array([columns[q] for q in qs], dtype=np.int64) for agent, qs in wanted.items()}
        n = len(self.possible_agents)
        if self.obs_mode == "global":
            onehots = dict(zip(self.possible_agents, np.eye(n)))
            size = dict.fromkeys(self.possible_agents, self.state_space.shape[0] + n)
        else:
            onehots = None
            size = {agent: idx.size for agent, idx in obs_index.items()}
        self.observation_spaces = {agent: spaces.Box(-np.inf, np.inf, (size[agent],), np.float64) for agent in size}
        return obs_index, onehots

    # --- PettingZoo API -------------------------------------------------------------------------

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Reset the robot (Gymnasium's reset noise); returns per-agent observations and infos."""
        observation, info = self._base.reset(seed=seed, options=options)
        self._t = 0
        self.agents = list(self.possible_agents)
        self._state = self._current_state(observation)
        return self._observations(), dict.fromkeys(self.agents, info)

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply every agent's action; all agents get the same reward, termination and truncation."""
        if not self.agents:
            raise ValueError("step() called without a running episode (it ended or never started); call reset() first")
        observation, reward, terminated, _, info = self._base.step(self._joint_action(actions))
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        self._state = self._current_state(observation)
        agents = self.agents
        if terminated or truncated:
            self.agents = []
        return (
            self._observations(),
            dict.fromkeys(agents, reward),
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            dict.fromkeys(agents, info),
        )

    def state(self) -> np.ndarray:
        """The global state, shape ``state_space.shape`` (see the class docstring)."""
        return self._state.copy()

    def render(self) -> np.ndarray | None:
        """A frame of the robot in ``render_mode`` (MUJOCO_GL=egl or osmesa when headless)."""
        return self._base.render()

    def close(self) -> None:
        self._base.close()

    # --- gathers, termination, physics state ----------------------------------------------------

    def observe(self, agent: str) -> np.ndarray:
        """``agent``'s current observation."""
        self._agent(agent)
        if self.layout.onehots is not None:
            return np.concatenate((self._state, self.layout.onehots[agent]))
        return self._state[self.layout.obs_index[agent]]

    def obs_indices(self, agent: str) -> np.ndarray | None:
        """Int64 indices with ``observe(agent) == state()[obs_indices(agent)]``; None in global mode
        (the observation is ``state()`` followed by the one-hot id, not a gather)."""
        self._agent(agent)
        return None if self.layout.onehots is not None else self.layout.obs_index[agent].copy()

    def act_indices(self, agent: str) -> np.ndarray:
        """Int64 indices of ``agent``'s actions in the single-agent action vector."""
        return self.layout.act_index[self._agent(agent)].copy()

    def is_terminal(self, states: np.ndarray) -> np.ndarray:
        """``(B, S)`` states -> ``(B,)`` bool: the scenario's termination rule (health ranges)."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim < 1 or states.shape[-1] != self.state_space.shape[0]:
            raise ValueError(f"states must have shape (B, {self.state_space.shape[0]}), got {states.shape}")
        if self._rule is None:
            return np.zeros(states.shape[:-1], dtype=bool)
        return self._rule.is_terminal(states)

    def get_physics_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of MuJoCo's ``(qpos (nq,), qvel (nv,))``."""
        return self._data.qpos.copy(), self._data.qvel.copy()

    def set_physics_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put the simulation in ``(qpos, qvel)``; derived quantities (contact forces...) are recomputed
        for that state, and the episode clock is left as it is."""
        qpos, qvel = np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64)
        expected = ((self._model.nq,), (self._model.nv,))
        if (qpos.shape, qvel.shape) != expected or not (np.isfinite(qpos).all() and np.isfinite(qvel).all()):
            raise ValueError(
                f"qpos and qvel must be finite arrays of shapes {expected[0]} and {expected[1]}, "
                f"got shapes {qpos.shape} and {qvel.shape}"
            )
        self._base.set_state(qpos, qvel)
        mujoco.mj_rnePostConstraint(self._model, self._data)
        self._state = self._current_state(self._base._get_obs())

    def get_env_state(self) -> dict[str, Any]:
        """A JSON-serializable snapshot from which :meth:`set_env_state` continues bit for bit: MuJoCo's
        full integration state (``mj_getState`` with ``mjSTATE_INTEGRATION``: time, qpos, qvel,
        activations, solver warm start, controls, ...), the global state, the reset-noise RNG, the
        episode clock and whether an episode is running. It also keeps the derived kinematics as they
        are (the v5 rewards read body positions left over from the previous step's forward pass, so
        recomputing them from qpos would change the next reward)."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(self._model, spec))
        mujoco.mj_getState(self._model, self._data, physics, spec)
        return {
            "physics": physics.tolist(),
            "derived": {name: getattr(self._data, name).tolist() for name in _DERIVED_FIELDS},
            "state": self._state.tolist(),
            "rng": self._base.np_random.bit_generator.state,
            "t": self._t,
            "running": bool(self.agents),
        }

    def set_env_state(self, snapshot: dict[str, Any]) -> None:
        """Restore a :meth:`get_env_state` snapshot (of an env built with the same arguments)."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.asarray(snapshot["physics"], dtype=np.float64)
        if physics.shape != (mujoco.mj_stateSize(self._model, spec),):
            raise ValueError(
                f"snapshot['physics'] has {physics.size} values; this {self.scenario} {self.agent_conf} "
                f"model needs {mujoco.mj_stateSize(self._model, spec)}"
            )
        mujoco.mj_setState(self._model, self._data, physics, spec)
        for name in _DERIVED_FIELDS:
            field = getattr(self._data, name)
            field[...] = np.asarray(snapshot["derived"][name], dtype=np.float64).reshape(field.shape)
        self._state = np.asarray(snapshot["state"], dtype=self.state_space.dtype)
        self._base.np_random.bit_generator.state = snapshot["rng"]
        self._t = int(snapshot["t"])
        self.agents = list(self.possible_agents) if snapshot["running"] else []

    # --- internals ------------------------------------------------------------------------------

    def _current_state(self, observation: np.ndarray) -> np.ndarray:
        if self._extras is None:
            return observation
        return np.concatenate((observation, self._extras.read(self._model, self._data)))

    def _observations(self) -> dict[str, np.ndarray]:
        state, layout = self._state, self.layout
        if layout.onehots is not None:
            return {agent: np.concatenate((state, onehot)) for agent, onehot in layout.onehots.items()}
        return {agent: state[idx] for agent, idx in layout.obs_index.items()}

    def _joint_action(self, actions: dict[str, np.ndarray]) -> np.ndarray:
        """The clipped float64 single-agent action; ValueError for malformed or non-finite actions."""
        try:  # the fast path: a dict of arrays with the right shapes and a real dtype
            if type(actions) is not dict or len(actions) != len(self._act_shapes):
                raise TypeError
            parts = [actions[agent] for agent in self.possible_agents]
            if [p.shape for p in parts] != self._act_shapes:
                raise TypeError
            joint = np.concatenate(parts, dtype=np.float64)
        except Exception:  # anything else is converted (lists...) or rejected by the full check
            checked = check_actions(actions, self.possible_agents, self.action_spaces)
            joint = np.concatenate([checked[agent] for agent in self.possible_agents], dtype=np.float64)
        if self._unpermute is not None:
            joint = joint[self._unpermute]
        square_norm = joint.dot(joint)  # NaN/inf iff an entry is non-finite (or huge)
        if not math.isfinite(square_norm) and not np.isfinite(joint).all():
            check_actions(actions, self.possible_agents, self.action_spaces)  # raises, naming the agent
        # measured: np.maximum/minimum slow the next MuJoCo step
        joint.clip(self.layout.action_low, self.layout.action_high, out=joint)
        if joint.dot(joint) != square_norm:
            self.clipped_steps += 1
        return joint

    def _agent(self, agent: str) -> str:
        if agent not in self.layout.act_index:
            raise ValueError(f"unknown agent {agent!r}; agents: {self.possible_agents}")
        return agent


#: ``parallel_env(scenario, agent_conf, agent_obsk=1, ...)`` builds a :class:`MaMuJoCoEnv`.
parallel_env = MaMuJoCoEnv


@contextlib.contextmanager
def _mujoco_warnings_as_python_warnings() -> Iterator[None]:
    """While compiling a model, collect MuJoCo's warnings (e.g. a deprecated compiler attribute) and
    send them to Python's ``warnings`` (shown once per message) after the block, instead of stderr and a
    ``MUJOCO_LOG.TXT`` in the working directory; the previous handler is restored. They are raised after
    MuJoCo's C code returns, so ``-W error`` turns them into an exception rather than an abort."""
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
    for message in messages:
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=3)


# mjData fields computed by the forward pass that rewards and observations read between steps.
_DERIVED_FIELDS = (
    "xpos",
    "xquat",
    "xmat",
    "xipos",
    "ximat",
    "xanchor",
    "xaxis",
    "geom_xpos",
    "geom_xmat",
    "site_xpos",
    "site_xmat",
    "subtree_com",
    "cinert",
    "cdof",
    "cvel",
    "cacc",
    "cfrc_int",
    "cfrc_ext",
    "qfrc_actuator",
    "actuator_force",
    "actuator_length",
    "actuator_velocity",
    "ten_length",
    "sensordata",
)


def _check_choice(name: str, value: Any, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")
