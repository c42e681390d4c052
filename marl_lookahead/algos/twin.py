"""The lookahead's twin of the real env: where the data of pi~ = psi(pi^k, pi^k) comes from.

:class:`Twin` is what the lookahead needs of one; two classes implement it:

- :class:`LearnedTwin`: a replay buffer of real transitions, a :class:`~marl_lookahead.model.DynamicsEnsemble`
  fitted on it and the batched model env stepping it (on envs with action masks, the env's
  ``action_mask_from_state`` rule, else a :class:`~marl_lookahead.model.masks.MaskClassifier` fitted
  with the dynamics);
- :class:`OracleTwin`: copies of the real env started from the real envs' current states, their steps
  not counted (an upper bound on what a perfect model gives).

Every method that measures something returns its ``lookahead/`` values as a dict.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch as th

from marl_lookahead.algos.normalization import Normalizer
from marl_lookahead.algos.policies import Agent, env_has_action_masks
from marl_lookahead.algos.rollout import RolloutBatch, RolloutCollector, env_actions, flatten
from marl_lookahead.algos.utils import CheckpointedPart, NothingToSave
from marl_lookahead.envs.vector import make_vec
from marl_lookahead.model import BatchedModelEnv, DynamicsEnsemble, FitReport, ReplayBuffer
from marl_lookahead.model.masks import MaskClassifier
from marl_lookahead.model.model_vec_env import ModelVecEnv
from marl_lookahead.model.signature import env_method

BUFFER_FILE, DYNAMICS_FILE, TWIN_FILE, MASKS_FILE = "buffer.npz", "dynamics.pt", "twin.pt", "mask_model.pt"
MASK_FIRST_FIT_STEPS = 500  # gradient steps of the mask classifier's first fit (then fit_steps each)

Logs = dict[str, float]


@runtime_checkable
class Twin(CheckpointedPart, Protocol):
    """A stand-in for the real env that pi^k is rolled out in to compute pi~."""

    def has_data(self) -> bool:
        """Whether it can start trajectories (the learned twin needs two buffer rows)."""

    def fit(self) -> Logs:
        """Update the model on the real data seen so far (Algorithm 1, line 4)."""

    @property
    def is_fitted(self) -> bool:
        """Whether it has had its first fit (a twin with nothing to fit always has)."""

    def rollout(self, policies: Mapping[str, Agent], rng: np.random.Generator) -> tuple[RolloutBatch, Logs]:
        """``(n_rollouts, horizon)`` steps of ``policies`` from the newest real states."""

    def add(self, batch: RolloutBatch, models: Mapping[str, Agent]) -> Logs:
        """Take in a real batch (Algorithm 1, line 7)."""


class LearnedTwin:
    """The dynamics-ensemble twin fitted on a replay buffer of real transitions.

    :param env_id: the real env (a fresh copy serves as the template: spaces, gathers, rules).
    :param env_kwargs: its keyword arguments.
    :param seed: seeds the ensemble (``seed``), the model env's sampling (``seed + 1``) and the mask
        classifier (``seed + 2``).
    :param n_rollouts: model trajectories per rollout.
    :param config: the :class:`~marl_lookahead.algos.lookahead_config.TwinConfig` (buffer, model and fit
        settings).
    :param normalizer: what the policies see of the model's raw transitions (None: them as they are).
    """

    def __init__(
        self, env_id: str, env_kwargs: dict[str, Any], seed: int, n_rollouts: int, config: Any,
        normalizer: Normalizer | None = None,
    ) -> None:  # fmt: skip
        from marl_lookahead.envs.registry import make

        self.config, self.normalizer = config, normalizer
        template = make(env_id, **env_kwargs)
        masked = env_has_action_masks(template)
        self.buffer = ReplayBuffer.for_env(template, config.buffer_size, masks=masked)
        self.dynamics = DynamicsEnsemble.for_env(template, **{"seed": seed, **config.model_kwargs})
        self.mask_model: MaskClassifier | None = None  # only for masked envs without a mask rule
        if masked and env_method(template, "action_mask_from_state") is None:
            self.mask_model = MaskClassifier(self.buffer.signature, seed=seed + 2)
        self.model_env = BatchedModelEnv(
            template,
            self.dynamics,
            self.buffer,
            horizon=config.model_horizon,
            batch_size=n_rollouts,
            start_window=config.start_window,
            sample=config.sample_model,
            max_disagreement=config.max_disagreement,
            seed=seed + 1,
            mask_model=self.mask_model,
        )
        self.collector: RolloutCollector | None = None  # built at the first rollout: no reset before a fit

    def has_data(self) -> bool:
        return len(self.buffer) >= 2

    @property
    def is_fitted(self) -> bool:
        return self.dynamics.is_fitted

    def fit(self) -> Logs:
        """Fit the ensemble on the buffer: until early stopping the first time, then ``fit_steps``
        gradient steps; the mask classifier, when there is one, ``MASK_FIRST_FIT_STEPS`` the first time,
        then ``fit_steps``."""
        cfg, logs = self.config, {}
        if self.mask_model is not None:
            steps = cfg.fit_steps if self.mask_model.is_fitted else MASK_FIRST_FIT_STEPS
            logs["mask_error"] = self.mask_model.fit(self.buffer, steps, cfg.fit_batch_size)
        if self.dynamics.is_fitted:
            budget = {"max_steps": cfg.fit_steps}
        else:
            budget = {"max_epochs": cfg.first_fit_epochs}
        report = self.dynamics.fit(self.buffer, batch_size=cfg.fit_batch_size, max_holdout=cfg.fit_holdout, **budget)
        return {**logs, **fit_logs(report)}

    def rollout(self, policies: Mapping[str, Agent], rng: np.random.Generator) -> tuple[RolloutBatch, Logs]:
        """From buffer states (``rng`` is not used: the model env has its own generator)."""
        if self.collector is None:
            self.collector = RolloutCollector(ModelVecEnv(self.model_env), normalizer=self.normalizer)
        else:
            self.collector.reset()
        counts = dict(self.model_env.counts)
        batch, _, _ = self.collector.collect(policies, self.config.model_horizon)
        keys = ("episodes", "cut_by_disagreement", "non_finite", "clipped")
        done = {key: self.model_env.counts[key] - counts[key] for key in keys}
        trajectories = max(1, done["episodes"])
        return batch, dict(
            model_reward_mean=float(batch.env_batch.reward.mean()),
            model_disagreement=float(np.mean(self.collector.vec_env.disagreement)),
            cut_by_disagreement_fraction=done["cut_by_disagreement"] / trajectories,
            non_finite_fraction=done["non_finite"] / trajectories,
            clipped_state_fraction=done["clipped"] / batch.size,
        )

    def add(self, batch: RolloutBatch, models: Mapping[str, Agent]) -> Logs:
        """A real batch's valid steps into the buffer, Box actions clipped to what the env received
        (and, on masked envs, each step's action masks)."""
        valid = flatten(batch.valid)

        def flat(x: np.ndarray) -> np.ndarray:
            return flatten(x)[valid]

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
        return {"buffer_size": float(len(self.buffer))}

    def state_dict(self) -> dict[str, Any]:
        """The ensemble, the model env's RNG and the mask classifier (the buffer is only added to after
        the real update, so a snapshot before an iteration needs no copy of it)."""
        state = {"dynamics": self.dynamics.state_dict(), "generator": self.model_env.generator.get_state()}
        if self.mask_model is not None:
            state["mask_model"] = self.mask_model.checkpoint()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.dynamics.load_state_dict(state["dynamics"])
        self.model_env.generator.set_state(state["generator"])
        if self.mask_model is not None:
            self.mask_model.restore(state["mask_model"])

    def write(self, folder: Path) -> None:
        """The buffer (npz), the ensemble, the model env's RNG and the mask classifier, if any
        (``torch.load(weights_only=True)``)."""
        self.buffer.save(folder / BUFFER_FILE)
        self.dynamics.save(folder / DYNAMICS_FILE)
        th.save({"generator": self.model_env.generator.get_state()}, folder / TWIN_FILE)
        if self.mask_model is not None:
            th.save(self.mask_model.checkpoint(), folder / MASKS_FILE)

    def read(self, folder: Path) -> None:
        names = (BUFFER_FILE, DYNAMICS_FILE, TWIN_FILE) + (() if self.mask_model is None else (MASKS_FILE,))
        missing = [name for name in names if not (folder / name).is_file()]
        if missing:
            raise FileNotFoundError(f"checkpoint {folder} is incomplete: missing {missing} (lookahead is on)")
        saved = ReplayBuffer.load(folder / BUFFER_FILE)
        if len(saved):
            data = saved.all()
            self.buffer.add_batch(
                data.state, data.obs, data.actions, data.reward, data.next_state, data.next_obs,
                data.terminated, data.truncated, data.masks,
            )  # fmt: skip
        self.dynamics.load_state_dict(th.load(folder / DYNAMICS_FILE, weights_only=True))
        self.model_env.generator.set_state(th.load(folder / TWIN_FILE, weights_only=True)["generator"])
        if self.mask_model is not None:
            self.mask_model.restore(th.load(folder / MASKS_FILE, weights_only=True))

    def close(self) -> None:
        pass


class OracleTwin(NothingToSave):
    """Copies of the real env, put in the real envs' current states before each rollout.

    :param env_id: the real env.
    :param env_kwargs: its keyword arguments.
    :param seed: seeds the copies (``seed + 1``; ``rollout``'s ``rng`` seeds their resets).
    :param n_rollouts: env copies (trajectories per rollout).
    :param horizon: steps per rollout.
    :param real: the trainer's real collector, whose envs' states the copies start from.
    :param normalizer: what the policies see of the copies' transitions (None: them as they are).
    """

    def __init__(
        self, env_id: str, env_kwargs: dict[str, Any], seed: int, n_rollouts: int, horizon: int,
        real: RolloutCollector, normalizer: Normalizer | None = None,
    ) -> None:  # fmt: skip
        self.horizon, self.real = horizon, real
        vec_env = make_vec(env_id, n_rollouts, seed=seed + 1, **env_kwargs)
        self.collector = RolloutCollector(vec_env, normalizer=normalizer)
        self._warned = False

    def has_data(self) -> bool:
        return True

    @property
    def is_fitted(self) -> bool:
        return True  # the real physics: nothing to fit

    def fit(self) -> Logs:
        return {}

    def rollout(self, policies: Mapping[str, Agent], rng: np.random.Generator) -> tuple[RolloutBatch, Logs]:
        """From the real envs' current states (cycled), when they can be copied; else fresh episodes."""
        self._start(int(rng.integers(2**31)))
        batch, _, _ = self.collector.collect(policies, self.horizon)
        return batch, {"model_reward_mean": float(batch.env_batch.reward.mean())}

    def _start(self, seed: int) -> None:
        """Reset the copies, then put them in the real envs' current states (cycled)."""
        self.collector.reset(seed)
        real = self.real
        try:
            snapshots = real.vec_env.get_env_states()
        except ValueError as error:
            if not self._warned:
                warnings.warn(
                    f"model='oracle': {error}; the oracle rollouts start from fresh episodes instead of the "
                    "current real states",
                    stacklevel=5,
                )
                self._warned = True
            return
        rows = np.arange(self.collector.vec_env.num_envs) % real.vec_env.num_envs
        self.collector.vec_env.set_env_states([snapshots[i] for i in rows])
        current = {key: value[rows] for key, value in real.state_dict().items()}
        current["episode_return"][:], current["episode_length"][:] = 0, 0
        self.collector.load_state_dict(current)

    def add(self, batch: RolloutBatch, models: Mapping[str, Agent]) -> Logs:
        return {}

    def close(self) -> None:
        self.collector.vec_env.close()


def fit_logs(report: FitReport) -> Logs:
    """The ``lookahead/model_*`` values of one ensemble fit."""
    return dict(
        model_holdout_nll=report.holdout_loss[-1],
        model_holdout_mse=float(np.mean(report.holdout_mse)),
        model_state_mse=report.state_mse,
        model_reward_r2=report.reward_r2,
        model_fit_steps=float(report.steps),
    )
