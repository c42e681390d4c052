"""Teammate lookahead (paper Algorithm 1; Algorithm 2 with HAPPO): its settings, the twin, diagnostics.

A lookahead iteration calls the update operator psi twice (see ``Trainer._iteration``):
``pi~ = psi(pi^k, pi^k)`` on twin data, on a throw-away copy of the actors with the real critic only
read, then ``pi^{k+1} = psi(pi~, pi^k)`` on real data sampled by ``mu = pi~``. This module holds
the rest: the replay buffer and :class:`~marl_lookahead.model.DynamicsEnsemble` (or, with
``model="oracle"``, copies of the real env whose steps are not counted), the model rollouts, and the
``lookahead/`` diagnostics such as the paper's ``KL(pi^{k+1} || pi^k) - KL(pi^{k+1} || pi~)``.

On envs with action masks the buffer stores the masks, the twin gives masks for its states (the env's
``action_mask_from_state`` rule, else a :class:`~marl_lookahead.model.masks.MaskClassifier` fitted with
the dynamics) and pi^k is rolled out and updated in the twin under them.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from marl_lookahead.algos.policies import Agent, action_distribution, env_has_action_masks
from marl_lookahead.algos.returns import ADVANTAGE_MODES
from marl_lookahead.algos.rollout import RolloutBatch, RolloutCollector, env_actions
from marl_lookahead.algos.update import CLIP_AROUND, UpdateConfig, UpdateStats
from marl_lookahead.algos.utils import check_positive
from marl_lookahead.envs.vector import make_vec
from marl_lookahead.model import BatchedModelEnv, DynamicsEnsemble, FitReport, ReplayBuffer
from marl_lookahead.model.masks import MaskClassifier
from marl_lookahead.model.signature import env_method

MODELS = ("learned", "oracle")
BUFFER_FILE, DYNAMICS_FILE, TWIN_FILE, MASKS_FILE = "buffer.npz", "dynamics.pt", "twin.pt", "mask_model.pt"
MASK_FIRST_FIT_STEPS = 500  # gradient steps of the mask classifier's first fit (then fit_steps each)
_SIZES = (
    "model_rollouts", "model_horizon", "start_window", "buffer_size", "fit_steps", "fit_batch_size",
    "fit_holdout",
)  # fmt: skip


@dataclass(frozen=True)
class LookaheadConfig:
    """Every setting of the lookahead. ``Trainer(..., lookahead=True)`` uses :meth:`for_env`.

    The class defaults are the MA-MuJoCo ones, sized so that a lookahead iteration on HalfCheetah 2x3
    costs at most twice a HAPPO iteration on one CPU core (``benchmarks/train_throughput.py
    --lookahead`` measures it).

    :param lookahead_steps: L, rounds of psi in the twin, each from the newest pi~ (paper C.2);
        0 turns the lookahead off (the trainer is then plain MAPPO / HAPPO).
    :param model: ``"learned"`` (the dynamics-ensemble twin fitted on the replay buffer) or
        ``"oracle"`` (copies of the real env started from the current real states; their steps are
        not counted: an upper bound on what a perfect model gives).
    :param warmup_steps: real steps of plain ``psi(pi^k, pi^k)`` before the first lookahead iteration
        (the first iteration is always plain: the buffer is empty).
    :param model_rollouts: parallel model trajectories per round.
    :param model_horizon: steps of each model trajectory (truncated there, bootstrapped by the critic).
    :param start_window: model trajectories start from states of the newest this many real transitions.
    :param buffer_size: replay buffer capacity, in real transitions.
    :param fit_steps: gradient steps of the incremental model fit in each lookahead iteration.
    :param first_fit_epochs: the first fit, when warm-up ends, runs until early stopping, at most this
        many epochs (None: no cap).
    :param fit_batch_size: model minibatch size.
    :param fit_holdout: at most this many buffer rows are held out to evaluate the model (early
        stopping, elites, the holdout diagnostics) in each fit.
    :param model_kwargs: arguments of :meth:`DynamicsEnsemble.for_env` (``members``, ``elites``,
        ``hidden``, ``lr``, ...; a dict given here replaces the default one); ``seed`` defaults to the
        trainer's.
    :param sample_model: model steps draw from a random elite's Gaussian (False: the elites' mean).
    :param max_disagreement: a model trajectory is cut (truncated, bootstrapped) where the ensemble
        disagreement exceeds this; None: never.
    :param clip_around: trust region of the real update around pi^k (``"start"``, with behaviour weight
        pi^k_i / mu_i) or around mu (``"behaviour"``, plain PPO ratio pi_i / mu_i).
    :param is_clip: upper bound of the behaviour weight pi^k_i / mu_i; None: exact (J(pi, mu)).
    :param factor_clip: HAPPO's factor over preceding agents (measured against mu) is clipped to
        ``[1 / factor_clip, factor_clip]``; None: not clipped.
    :param rho_bar: V-trace truncation of the joint ratio prod_i pi^k_i / mu_i in the TD term.
    :param c_bar: V-trace truncation of the joint ratio in the trace.
    :param advantage: ``"action"`` or ``"lambda"``, see :func:`~marl_lookahead.algos.returns.vtrace`.
    """

    lookahead_steps: int = 1
    model: str = "learned"
    warmup_steps: int = 50_000
    model_rollouts: int = 256
    model_horizon: int = 15
    start_window: int = 1_000
    buffer_size: int = 50_000
    fit_steps: int = 40
    first_fit_epochs: int | None = 50
    fit_batch_size: int = 256
    fit_holdout: int = 1_000
    model_kwargs: dict[str, Any] = field(
        default_factory=lambda: {"members": 5, "elites": 3, "hidden": [128, 128, 128]}
    )
    sample_model: bool = True
    max_disagreement: float | None = None
    clip_around: str = "start"
    is_clip: float | None = None
    factor_clip: float | None = None
    rho_bar: float = 1.0
    c_bar: float = 1.0
    advantage: str = "action"

    def __post_init__(self) -> None:
        choices = (("model", MODELS), ("clip_around", CLIP_AROUND), ("advantage", ADVANTAGE_MODES))
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is not allowed; use one of {allowed}")
        for name in ("lookahead_steps", "warmup_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name}={value!r} is not allowed; it must be an int >= 0")
        for name in _SIZES:
            check_positive(name, getattr(self, name), integer=True)
        if self.first_fit_epochs is not None:
            check_positive("first_fit_epochs", self.first_fit_epochs, integer=True)
        if self.max_disagreement is not None:
            check_positive("max_disagreement", self.max_disagreement)
        if not isinstance(self.model_kwargs, Mapping):
            raise TypeError(
                f"model_kwargs={self.model_kwargs!r} is not allowed; use a dict of "
                "DynamicsEnsemble.for_env arguments"
            )
        self.update_config(UpdateConfig())  # checks is_clip, factor_clip, rho_bar and c_bar

    @classmethod
    def for_env(cls, env_id: str, **overrides: Any) -> "LookaheadConfig":
        """The defaults for ``env_id``: the ``lookahead`` part of its preset, if it has one (one
        iteration of warm-up and a tiny model on the toy games), then ``overrides``."""
        from marl_lookahead.algos.presets import lookahead_preset

        return cls(**{**lookahead_preset(env_id), **overrides})

    def update_config(self, plain: UpdateConfig) -> UpdateConfig:
        """The real update psi(pi~, pi^k): ``plain``'s algo, gamma and lambda with these V-trace and
        trust-region settings."""
        names = ("clip_around", "is_clip", "factor_clip", "rho_bar", "c_bar", "advantage")
        return dataclasses.replace(plain, **{name: getattr(self, name) for name in names})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class _NumpyTwin:
    """A :class:`BatchedModelEnv` in the numpy layout of ``VecParallelEnv`` (what
    :class:`RolloutCollector` steps); keeps the mean ensemble disagreement of each step."""

    def __init__(self, twin: BatchedModelEnv) -> None:
        self.twin, self.num_envs = twin, twin.num_envs
        self.disagreement: list[float] = []

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.twin.reset(seed=seed)
        self.disagreement = []
        return _numpy(obs), _numpy(info)

    def step(self, actions: dict[str, np.ndarray]) -> tuple[Any, ...]:
        obs, rewards, terminated, truncated, info = self.twin.step(actions)
        self.disagreement.append(float(info["disagreement"].mean()))
        return _numpy(obs), rewards.numpy(), terminated.numpy(), truncated.numpy(), _numpy(info)


def _numpy(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {key: _numpy(value) for key, value in tree.items()}
    return tree.numpy() if isinstance(tree, th.Tensor) else tree


class Lookahead:
    """The twin and its data for one trainer: ``fit_model``, ``rollout`` (data for pi~), ``add``
    (real transitions into the buffer) and the per-iteration diagnostics in ``logs``.

    :param config: the settings.
    :param env_id: the trainer's env (a fresh copy serves as the twin's template).
    :param env_kwargs: its keyword arguments.
    :param seed: seeds the dynamics ensemble, the twin's sampling and the oracle copies.
    """

    def __init__(
        self, config: LookaheadConfig, env_id: str, env_kwargs: dict[str, Any], seed: int | None
    ) -> None:
        from marl_lookahead.envs.registry import make

        self.config = config
        self.logs: dict[str, float] = {}
        self.buffer: ReplayBuffer | None = None
        self.dynamics: DynamicsEnsemble | None = None
        self._warned = False
        base_seed = 0 if seed is None else seed
        if config.model == "oracle":
            self.twin = None
            oracle = make_vec(env_id, config.model_rollouts, seed=base_seed + 1, **env_kwargs)
            self.collector: RolloutCollector | None = RolloutCollector(oracle)
            return
        template = make(env_id, **env_kwargs)
        masked = env_has_action_masks(template)
        self.buffer = ReplayBuffer.for_env(template, config.buffer_size, masks=masked)
        self.dynamics = DynamicsEnsemble.for_env(template, **{"seed": base_seed, **config.model_kwargs})
        self.mask_model: MaskClassifier | None = None  # only for masked envs without a mask rule
        if masked and env_method(template, "action_mask_from_state") is None:
            self.mask_model = MaskClassifier(self.buffer.signature, seed=base_seed + 2)
        self.twin = BatchedModelEnv(
            template,
            self.dynamics,
            self.buffer,
            horizon=config.model_horizon,
            batch_size=config.model_rollouts,
            start_window=config.start_window,
            sample=config.sample_model,
            max_disagreement=config.max_disagreement,
            seed=base_seed + 1,
            mask_model=self.mask_model,
        )
        self.collector = None  # built at the first rollout: a twin cannot reset before its first fit

    # ------------------------------------------------------------------ the iteration's steps
    def ready(self, num_timesteps: int) -> bool:
        """Whether warm-up is over: ``warmup_steps`` real steps done and, for the learned twin, data."""
        has_data = self.buffer is None or len(self.buffer) >= 2
        return num_timesteps >= max(1, self.config.warmup_steps) and has_data

    def fit_model(self) -> None:
        """Fit the dynamics ensemble on the buffer: until early stopping the first time, then
        ``fit_steps`` gradient steps per iteration (the oracle needs no fit); the mask classifier, when
        there is one, ``MASK_FIRST_FIT_STEPS`` the first time, then ``fit_steps``."""
        if self.dynamics is None:
            return
        cfg = self.config
        if self.mask_model is not None:
            steps = cfg.fit_steps if self.mask_model.is_fitted else MASK_FIRST_FIT_STEPS
            self.logs["mask_error"] = self.mask_model.fit(self.buffer, steps, cfg.fit_batch_size)
        if self.dynamics.is_fitted:
            budget = {"max_steps": cfg.fit_steps}
        else:
            budget = {"max_epochs": cfg.first_fit_epochs}
        report = self.dynamics.fit(
            self.buffer, batch_size=cfg.fit_batch_size, max_holdout=cfg.fit_holdout, **budget
        )
        self._log_fit(report)

    def rollout(
        self, policies: Mapping[str, Agent], real: RolloutCollector, rng: np.random.Generator
    ) -> RolloutBatch:
        """``model_rollouts`` x ``model_horizon`` steps of ``policies`` in the twin, from the newest real
        states (learned: buffer states; oracle: the real envs' current states, when they can be
        copied; ``rng`` seeds the oracle's resets). Records the rollout diagnostics in ``logs``."""
        cfg = self.config
        if self.twin is not None:
            if self.collector is None:
                self.collector = RolloutCollector(_NumpyTwin(self.twin))
            else:
                self.collector.reset()
            counts = dict(self.twin.counts)
        else:
            self._start_oracle(real, int(rng.integers(2**31)))
        batch, _, _ = self.collector.collect(policies, cfg.model_horizon)
        self.logs["model_reward_mean"] = float(batch.reward.mean())
        if self.twin is not None:
            keys = ("episodes", "cut_by_disagreement", "non_finite", "clipped")
            done = {key: self.twin.counts[key] - counts[key] for key in keys}
            trajectories = max(1, done["episodes"])
            self.logs.update(
                model_disagreement=float(np.mean(self.collector.vec_env.disagreement)),
                cut_by_disagreement_fraction=done["cut_by_disagreement"] / trajectories,
                non_finite_fraction=done["non_finite"] / trajectories,
                clipped_state_fraction=done["clipped"] / batch.size,
            )
        return batch

    def add(self, batch: RolloutBatch, models: Mapping[str, Agent]) -> None:
        """Add a real batch's valid steps to the buffer, Box actions clipped to what the env received
        (and, on masked envs, each step's action masks)."""
        if self.buffer is None:
            return
        valid = batch.valid.reshape(-1)

        def flat(x: np.ndarray) -> np.ndarray:
            return x.reshape(batch.size, *x.shape[2:])[valid]

        parts = batch.agents
        masks = None
        if self.buffer.has_masks:
            masks = {agent: flat(part.action_mask) for agent, part in parts.items()}
        self.buffer.add_batch(
            flat(batch.state),
            {agent: flat(part.obs) for agent, part in parts.items()},
            env_actions(models, {agent: flat(part.actions) for agent, part in parts.items()}),
            flat(batch.reward),
            flat(batch.next_state),
            {agent: flat(part.next_obs) for agent, part in parts.items()},
            flat(batch.terminated),
            flat(batch.truncated),
            masks,
        )
        self.logs["buffer_size"] = float(len(self.buffer))

    def _start_oracle(self, real: RolloutCollector, seed: int) -> None:
        """Reset the oracle copies, then put them in the real envs' current states (cycled)."""
        self.collector.reset(seed)
        try:
            snapshots = real.vec_env.get_env_states()
        except ValueError as error:
            if not self._warned:
                warnings.warn(
                    f"model='oracle': {error}; the oracle rollouts start from fresh episodes instead of the "
                    "current real states",
                    stacklevel=3,
                )
                self._warned = True
            return
        rows = np.arange(self.collector.vec_env.num_envs) % real.vec_env.num_envs
        self.collector.vec_env.set_env_states([snapshots[i] for i in rows])
        current = {key: value[rows] for key, value in real.state_dict().items()}
        current["episode_return"][:], current["episode_length"][:] = 0, 0
        self.collector.load_state_dict(current)

    # ------------------------------------------------------------------ diagnostics
    def _log_fit(self, report: FitReport) -> None:
        self.logs.update(
            model_holdout_nll=report.holdout_loss[-1],
            model_holdout_mse=float(np.mean(report.holdout_mse)),
            model_state_mse=report.state_mse,
            model_reward_r2=report.reward_r2,
            model_fit_steps=float(report.steps),
        )

    def log_updates(self, lookahead_stats: UpdateStats, real_stats: UpdateStats) -> None:
        """How far pi~ moved from pi^k in the twin, the joint ratio and the behaviour weights."""
        for agent, values in lookahead_stats.agents.items():
            self.logs[f"{agent}/lookahead_kl"] = values["approx_kl"]
        for key, value in real_stats.rho.items():
            self.logs[f"rho_{key}"] = value
        for agent, values in real_stats.agents.items():
            self.logs[f"{agent}/weight_mean"] = values["weight_mean"]
            self.logs[f"{agent}/weight_max"] = values["weight_max"]

    def log_kl_gain(
        self,
        start: Mapping[str, th.distributions.Distribution],
        new: Mapping[str, Agent],
        lookahead: Mapping[str, Agent],
        batch: RolloutBatch,
    ) -> None:
        """``KL(pi^{k+1} || pi^k) - KL(pi^{k+1} || pi~)`` per agent and averaged over agents, on the
        real batch's observations (positive: pi~ pointed where the agents went)."""
        after, predicted = action_distributions(new, batch), action_distributions(lookahead, batch)
        gains = []
        for agent in new:
            to_start, to_lookahead = _kl(after[agent], start[agent]), _kl(after[agent], predicted[agent])
            gains.append(to_start - to_lookahead)
            self.logs.update({
                f"{agent}/kl_gain": gains[-1],
                f"{agent}/kl_new_start": to_start,
                f"{agent}/kl_new_lookahead": to_lookahead,
            })  # fmt: skip
        self.logs["kl_gain"] = float(np.mean(gains))

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: Path) -> None:
        """Write the buffer (npz), the ensemble, the twin's RNG and the mask classifier, if any
        (``torch.load(weights_only=True)``)."""
        if self.buffer is None:
            return
        self.buffer.save(path / BUFFER_FILE)
        self.dynamics.save(path / DYNAMICS_FILE)
        th.save({"generator": self.twin.generator.get_state()}, path / TWIN_FILE)
        if self.mask_model is not None:
            th.save(self.mask_model.checkpoint(), path / MASKS_FILE)

    def load(self, path: Path) -> None:
        """Restore :meth:`save`'s files into this (freshly built) lookahead."""
        if self.buffer is None:
            return
        names = (BUFFER_FILE, DYNAMICS_FILE, TWIN_FILE) + (() if self.mask_model is None else (MASKS_FILE,))
        missing = [name for name in names if not (path / name).is_file()]
        if missing:
            raise FileNotFoundError(f"checkpoint {path} is incomplete: missing {missing} (lookahead is on)")
        saved = ReplayBuffer.load(path / BUFFER_FILE)
        if len(saved):
            data = saved.all()
            self.buffer.add_batch(
                data.state, data.obs, data.actions, data.reward, data.next_state, data.next_obs,
                data.terminated, data.truncated, data.masks,
            )  # fmt: skip
        self.dynamics.load_state_dict(th.load(path / DYNAMICS_FILE, weights_only=True))
        self.twin.generator.set_state(th.load(path / TWIN_FILE, weights_only=True)["generator"])
        if self.mask_model is not None:
            self.mask_model.restore(th.load(path / MASKS_FILE, weights_only=True))

    def state_dict(self) -> dict[str, Any] | None:
        """In-memory copy of the parts an iteration changes before its real update (models and RNG)."""
        if self.dynamics is None:
            return None
        state = {"dynamics": self.dynamics.state_dict(), "generator": self.twin.generator.get_state()}
        if self.mask_model is not None:
            state["mask_model"] = self.mask_model.checkpoint()
        return state

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        """Restore a :meth:`state_dict`."""
        if state is not None:
            self.dynamics.load_state_dict(state["dynamics"])
            self.twin.generator.set_state(state["generator"])
            if self.mask_model is not None:
                self.mask_model.restore(state["mask_model"])

    def close(self) -> None:
        """Close the oracle's env copies."""
        if self.twin is None:
            self.collector.vec_env.close()


@th.no_grad()
def action_distributions(
    models: Mapping[str, Agent], batch: RolloutBatch
) -> dict[str, th.distributions.Distribution]:
    """Each agent's torch action distribution on the batch's observations, flattened to ``(T * n,)``
    (masked by the batch's action masks, where it has them)."""
    out = {}
    for agent, model in models.items():
        part, device = batch.agents[agent], model.policy.device
        flat = th.as_tensor(part.obs.reshape(batch.size, *part.obs.shape[2:]), device=device)
        mask = None
        if part.action_mask is not None:
            mask = th.as_tensor(part.action_mask.reshape(batch.size, -1), device=device)
        out[agent] = action_distribution(model, flat, mask).distribution
    return out


def _kl(p: th.distributions.Distribution, q: th.distributions.Distribution) -> float:
    kl = th.distributions.kl_divergence(p, q)
    return float((kl.sum(-1) if kl.dim() > 1 else kl).mean())
