"""The Trainer: SB3 PPO agents trained jointly as IPPO / MAPPO / HAPPO, optionally with the paper's
teammate lookahead (Algorithm 1; Algorithm 2 with HAPPO).

Each iteration k (:meth:`Trainer._iteration`) asks its forecast (:mod:`~marl_lookahead.algos.forecast`)
for the behaviour policies mu, collects a real rollout with them and applies the update operator
``pi^{k+1} = psi(mu, pi^k)``; the forecast then takes in the real batch and the probes
(:mod:`~marl_lookahead.algos.probes`) measure the step. Plain: mu = pi^k. Lookahead: mu = pi~ =
psi(pi^k, pi^k) computed on data of the learned twin, so psi runs twice.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback

from marl_lookahead.algos import state
from marl_lookahead.algos.critic import CentralCritic, critic_defaults_from_agents
from marl_lookahead.algos.forecast import Clock, Forecast, ForecastSetting, Proposal, PsiContext
from marl_lookahead.algos.iteration_log import IterationStats, make_logger, mean_return, record_iteration
from marl_lookahead.algos.lookahead import make_forecast
from marl_lookahead.algos.lookahead_config import LookaheadConfig, lookahead_of
from marl_lookahead.algos.normalization import Normalizer, make_normalizer
from marl_lookahead.algos.policies import (
    Agent,
    agent_models,
    check_env_spaces,
    check_models,
    shared_hyperparameters,
)
from marl_lookahead.algos.probes import Probes
from marl_lookahead.algos.progress import NO_PROGRESS, TrainingProgress
from marl_lookahead.algos.rollout import RolloutBatch, RolloutCollector, evaluate_policies
from marl_lookahead.algos.update import ALGOS, NonFiniteError, UpdateConfig, update_in_place, update_order
from marl_lookahead.algos.utils import check_positive, timed, torch_threads
from marl_lookahead.envs.contract import VectorEnv
from marl_lookahead.envs.errors import NonFiniteEnvError
from marl_lookahead.envs.vec_config import VecConfig, vec_config
from marl_lookahead.envs.vector import make_vec


class Trainer:
    """Train one SB3 ``PPO`` per agent of a cooperative env as IPPO, MAPPO or HAPPO, with or without
    teammate lookahead.

    Envs with per-agent action masks (``infos[agent]["action_mask"]``) take ``sb3_contrib.MaskablePPO``
    agents instead: actions are sampled, updated and evaluated under the mask of each step, and the
    lookahead's model rollouts under the twin's masks. Envs that report ``infos[agent]["success"]`` at
    episode ends get ``rollout/success_rate`` in the logs and ``"success_rate"`` in :meth:`evaluate`.

    :param env: a registered env id, e.g. ``"mamujoco/HalfCheetah-2x3-v0"``.
    :param models: ``{agent: PPO}`` (any per-agent spaces, Box or Discrete actions; ``MaskablePPO`` on
        masked envs); default: :func:`agent_models` with SB3's defaults.
    :param algo: ``"ippo"`` (each agent's SB3 value head on its local obs), ``"mappo"`` (simultaneous
        update, centralized critic) or ``"happo"`` (sequential update with the factor M).
    :param n_envs: parallel envs; one iteration collects ``n_steps * n_envs`` env steps.
    :param n_steps: steps per env per iteration; ``gamma`` and ``gae_lambda`` likewise. None: the value
        all models share (a conflict raises); a value here is written into every model.
    :param fixed_order: HAPPO updates the agents in ``possible_agents`` order instead of a fresh random
        order each iteration.
    :param mean_bound_coef: weight of the actor-loss penalty on Gaussian means outside the Box action
        bounds (:class:`UpdateConfig`; every psi pass, the lookahead's included); 0: none. How far the
        means lie outside is logged every iteration as ``actions/<agent>/mean_out_of_bounds`` and
        ``_fraction`` (``actions/<agent>/lookahead_mean_out_of_bounds`` for pi~).
    :param lookahead: False (plain), True (:meth:`LookaheadConfig.for_env` defaults), a
        :class:`LookaheadConfig` or a dict of its fields (overriding those defaults); with
        ``lookahead_steps=0`` training is exactly plain.
    :param critic_kwargs: arguments of :class:`CentralCritic` (``net_arch``, ``learning_rate``, ...).
        ``n_epochs`` and ``batch_size`` left out follow the agents, as SB3 trains its value head in
        the policy's own epochs and minibatches: the agents' ``n_epochs`` / ``batch_size`` when they
        all agree, else the first agent's (in ``possible_agents`` order) with a warning. Which fields
        were taken from the agents is :attr:`critic_from_agents` and is recorded in checkpoints.
    :param env_kwargs: passed to :func:`marl_lookahead.make` for every env copy (JSON-serializable).
    :param vec: how the env copies run (:class:`~marl_lookahead.envs.vec_config.VecConfig`: the backend
        ``"sync"`` / ``"async"`` / ``"ray"`` / ``"native"``, ``step_timeout``, ``on_non_finite``, the Ray
        actor options ``envs_per_actor`` / ``on_worker_failure`` / ...), a mapping of its fields or a
        backend name; None: the env's default backend (its native vector env where it registers one,
        else ``"sync"``). A mapping, a name or None leave ``on_non_finite`` at ``"raise"`` (a
        ``VecConfig`` is taken as it is): a NaN/inf obs, state or reward stops training like a non-finite
        loss (checkpoint of the last good state, error naming the env and the iteration); ``"reset"``
        resets that env copy, leaves the step out of training and counts it
        (``rollout/non_finite_resets``); ``"ignore"`` passes the numbers on. With ``"ray"``, an env actor
        that dies or hangs is restarted (``on_worker_failure="restart"``) and its lost step left out of
        training, counted in ``rollout/worker_restarts``.
    :param seed: seeds the envs, the torch global RNG (action sampling) and the trainer's RNG (HAPPO
        order, minibatches).
    :param log_dir: folder of the csv / tensorboard logs.
    :param log_formats: SB3 logger formats, from ``("stdout", "csv", "tensorboard", "json", "log")``.
    :param verbose: 0 silences stdout logging.
    :param stats_window_size: episodes averaged in ``rollout/ep_rew_mean``, ``ep_len_mean`` and
        ``success_rate``.
    :param nan_checkpoint: where the last good state is saved when a loss, parameter or (with
        ``on_non_finite="raise"``) env output becomes non-finite (default:
        ``<log_dir or cwd>/nan_checkpoint``).
    :param device: torch device of the centralized critic (and of the default models).
    :param batched_actors: sample rollout and evaluation actions with one batched forward pass per
        group of agents whose actor networks have the same shapes (:class:`BatchedActors`; the agents'
        SB3 policies stay the source of truth, re-stacked every rollout). Off by default: it equals the
        per-agent path only up to float32 rounding (``baddbmm`` vs ``addmm``), not bit for bit.
    :param normalize_observations: the policies and the critic see each agent's observation and the
        global state as ``clip((x - mean) / sqrt(var + 1e-8), +-clip_observations)`` with running
        statistics of the real transitions (:mod:`~marl_lookahead.algos.normalization`; the lookahead's
        twin models raw ones). The SB3 zips of :meth:`save` have the map folded into their first layers
        and act on raw observations. Box observations and ``MlpPolicy`` agents only.
    :param normalize_reward: the update sees rewards divided by the running std of each env copy's
        discounted return (``gamma``), clipped to ``+-clip_reward`` (VecNormalize's ``norm_reward``).
    :param clip_observations: bound of the normalized observations and states (> 0).
    :param clip_reward: bound of the scaled rewards (> 0).
    :param threads: torch intra-op threads while the trainer works (:meth:`learn`, :meth:`evaluate`);
        the process's own count is restored when they return, so a library user's setting is never
        changed. 1 (default) suits nets of this size (a second thread does not pay for 100-row
        minibatches of 128-wide MLPs, and several training processes then do not fight over the cores);
        None leaves the process's setting alone (set it with ``torch.set_num_threads``). Logged as
        ``time/threads``.
    """

    def __init__(
        self,
        env: str,
        models: Mapping[str, Agent] | None = None,
        algo: str = "mappo",
        *,
        n_envs: int = 1,
        n_steps: int | None = None,
        gamma: float | None = None,
        gae_lambda: float | None = None,
        fixed_order: bool = False,
        mean_bound_coef: float = 0.0,
        lookahead: bool | LookaheadConfig | Mapping[str, Any] = False,
        critic_kwargs: dict[str, Any] | None = None,
        env_kwargs: dict[str, Any] | None = None,
        vec: VecConfig | Mapping[str, Any] | str | None = None,
        seed: int | None = None,
        log_dir: str | None = None,
        log_formats: Sequence[str] = ("stdout",),
        verbose: int = 1,
        stats_window_size: int = 100,
        nan_checkpoint: str | None = None,
        device: str = "cpu",
        batched_actors: bool = False,
        normalize_observations: bool = False,
        normalize_reward: bool = False,
        clip_observations: float = 10.0,
        clip_reward: float = 10.0,
        threads: int | None = 1,
    ) -> None:
        if not isinstance(env, str):
            raise TypeError(f"env must be a registered env id (str), got {type(env).__name__}")
        if algo not in ALGOS:
            raise ValueError(f"algo={algo!r} is not allowed; use one of {ALGOS}")
        self.vec = vec_config(vec, on_non_finite="raise")
        check_positive("n_envs", n_envs, integer=True)
        check_positive("stats_window_size", stats_window_size, integer=True)
        if n_steps is not None:
            check_positive("n_steps", n_steps, integer=True)
        if threads is not None:
            check_positive("threads", threads, integer=True)
        self.threads = threads
        self.lookahead_config = lookahead_of(lookahead, env)
        self.env_id, self.algo, self.n_envs, self.seed = env, algo, int(n_envs), seed
        self.env_kwargs = dict(env_kwargs or {})
        self.fixed_order = bool(fixed_order)
        self.stats_window_size = stats_window_size
        if seed is not None:
            th.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.vec_env: VectorEnv = make_vec(env, self.n_envs, self.vec, seed=seed, **self.env_kwargs)
        try:
            masked = self.vec_env.has_action_masks
            check_env_spaces(self.vec_env, masked)
            self.models: dict[str, Agent] = (
                dict(models) if models is not None else agent_models(env, seed=seed, device=device, masked=masked)
            )
            check_models(self.models, self.vec_env)
            shared = shared_hyperparameters(self.models, gamma=gamma, gae_lambda=gae_lambda, n_steps=n_steps)
            check_positive("n_steps", shared["n_steps"], integer=True)
            self.n_steps = int(shared["n_steps"])
            # psi(pi^k, pi^k): the plain real update, the lookahead's update and the plain noise floor
            self.on_policy_config = UpdateConfig(
                algo, shared["gamma"], shared["gae_lambda"], self.fixed_order, mean_bound_coef=mean_bound_coef
            )
            self.critic_from_agents: dict[str, int] = {}  # critic fields defaulted to the agents' values
            self.critic = None if algo == "ippo" else self._build_critic(critic_kwargs or {}, device)
            self.normalizer: Normalizer | None = make_normalizer(
                self.models, None if self.critic is None else self.critic.config["state_dim"], self.n_envs,
                shared["gamma"], observations=normalize_observations, reward=normalize_reward,
                clip_observations=clip_observations, clip_reward=clip_reward,
            )  # fmt: skip
            self.log_dir, self.log_formats, self.verbose = log_dir, tuple(log_formats), verbose
            self.logger = make_logger(log_dir, self.log_formats, verbose)
            self.batched_actors = bool(batched_actors)
            self.clip_observations, self.clip_reward = clip_observations, clip_reward
            self.collector = RolloutCollector(
                self.vec_env, seed=seed, batched_actors=self.batched_actors, normalizer=self.normalizer
            )
            look = self.lookahead_config
            if look is not None:
                look.check_trainer(algo, self.n_envs)
            # where mu comes from (NoForecast: mu = pi^k) and the measurements beside the step
            self.forecast: Forecast = make_forecast(look, ForecastSetting(
                env, self.env_kwargs, seed, self.n_envs * self.n_steps, self.collector, self.normalizer,
                PsiContext(self.critic, self.rng, self.on_policy_config),
            ))  # fmt: skip
            self.probes = Probes(0 if look is None else look.probes.diagnostic_every, seed, self.critic)
            # psi(mu, pi^k) with mu != pi^k: the real update of a lookahead iteration
            self.off_policy_config = (
                self.on_policy_config if look is None else look.off_policy_config(self.on_policy_config)
            )
        except Exception:
            self.vec_env.close()
            raise
        self.last_iteration = IterationStats()  # what the last iteration did (empty before the first)
        self.num_timesteps, self.iteration = 0, 0
        self._progress: TrainingProgress = NO_PROGRESS  # learn's progress bar while it runs
        self.episodes: deque[tuple[float, int]] = deque(maxlen=stats_window_size)
        self.successes: deque[float] = deque(maxlen=stats_window_size)  # of episodes that report one
        self.nan_checkpoint = nan_checkpoint

    def _build_critic(self, critic_kwargs: dict[str, Any], device: str) -> CentralCritic:
        shape = self.vec_env.state_space.shape
        if len(shape) != 1:
            raise ValueError(f"the env's state_space must be flat (S,) for the critic, got shape {shape}")
        self.critic_from_agents = critic_defaults_from_agents(self.models, critic_kwargs)
        return CentralCritic(shape[0], device=device, **{**critic_kwargs, **self.critic_from_agents})

    # ------------------------------------------------------------------ training
    def learn(
        self,
        total_timesteps: int,
        callback: BaseCallback | Sequence[BaseCallback] | Any = None,
        progress_bar: bool = False,
        log_interval: int = 1,
    ) -> Trainer:
        """Train for ``total_timesteps`` more env steps (whole iterations, so it may run a little over).

        :param callback: an SB3 ``BaseCallback`` (or list, or ``fn(locals, globals) -> bool``); its
            ``on_step`` runs once per iteration, after the update; returning False stops training.
        :param progress_bar: show a bar that moves with every vector step, with steps/s, the latest mean
            episode return and, in iterations longer than a few seconds, the phase (rollout, update, ...).
        :param log_interval: dump the logger every this many iterations.
        """
        check_positive("total_timesteps", total_timesteps, integer=True)
        check_positive("log_interval", log_interval, integer=True)
        with torch_threads(self.threads):
            return self._learn(int(total_timesteps), callback, progress_bar, log_interval)

    def _learn(self, total_timesteps: int, callback: Any, progress_bar: bool, log_interval: int) -> Trainer:
        end = self.num_timesteps + int(total_timesteps)
        start_steps, start_time = self.num_timesteps, time.perf_counter()
        callback = self._init_callback(callback)
        callback.on_training_start(locals(), globals())
        self._progress = bar = TrainingProgress(int(total_timesteps), enabled=progress_bar)
        try:
            while self.num_timesteps < end:
                self._set_progress(end)
                parts = state.trainer_parts(self)
                last_good = state.snapshot(parts)  # what a non-finite value returns to
                try:
                    stats = self._iteration(callback)
                except (NonFiniteError, NonFiniteEnvError) as error:
                    state.stop_on_non_finite(self, error, last_good)
                self.last_iteration = stats
                record_iteration(self, stats, start_steps, start_time)
                if self.iteration % log_interval == 0:
                    self.logger.dump(step=self.num_timesteps)
                bar.end_iteration(
                    self.num_timesteps - start_steps, mean_return(self.episodes) if self.episodes else None
                )
                callback.update_locals(locals())
                if not callback.on_step():
                    break
        finally:
            bar.close()
            self._progress = NO_PROGRESS
        callback.on_training_end()
        for model in self.models.values():
            model.num_timesteps = self.num_timesteps
        return self

    def _iteration(self, callback: BaseCallback) -> IterationStats:
        """Iteration k of the paper's Algorithm 1 (Algorithm 2 with HAPPO). Plain training and warm-up
        have mu = pi^k; a lookahead iteration has mu = pi^k + alpha (pi~ - pi^k), pi~ from the forecast
        (the twin's psi(pi^k, pi^k), or a twin-free control)."""
        stats, pi_k = IterationStats(), self.models
        order = self._shared_order()  # HAPPO: one agent order for both psi passes (Algorithm 2), or None
        mu = self.forecast.propose(pi_k, order, self._clock())  # lines 4-5: refit the twin, pi~, mu
        batch = self._collect(mu, callback, stats)  # line 6: roll out mu in the real env
        self.probes.before_update(pi_k, batch, mu, order, self._update_config(mu), self.iteration, stats.times)
        pi_k1 = self._psi(mu, pi_k, batch, order, stats)  # line 6: pi^{k+1} = psi(mu, pi^k)
        stats.lookahead.update(self.forecast.observe(batch, pi_k1))  # line 7: the twin takes in the real data
        self.probes.after_update(pi_k1, batch, mu, stats.update, stats)
        self.iteration += 1
        return stats

    def _clock(self) -> Clock:
        return Clock(self.num_timesteps, self.iteration, self._progress.phase)

    def _update_config(self, mu: Proposal) -> UpdateConfig:
        """psi's settings for data of ``mu``: on-policy when mu = pi^k, else the lookahead's V-trace and
        trust-region settings."""
        return self.on_policy_config if mu.lookahead is None else self.off_policy_config

    def _shared_order(self) -> list[str] | None:
        """HAPPO's agent order drawn before the lookahead, when the forecast shares one between the two
        psi passes this iteration (the paper's Algorithm 2); else None (each pass draws its own)."""
        if not self.forecast.shares_order(self.num_timesteps):
            return None
        return update_order(list(self.models), self.on_policy_config, self.rng)

    def _collect(self, mu: Proposal, callback: BaseCallback, stats: IterationStats) -> RolloutBatch:
        """The real rollout of ``n_steps`` per env copy with the behaviour policies mu (counted in
        ``num_timesteps`` and the episode statistics); ``stats`` records it and the proposal's logs."""
        stats.lookahead.update(mu.logs)
        stats.times.update(mu.times)
        callback.on_rollout_start()
        with self._progress.phase("rollout"), timed(stats.times, "real_rollout"):
            batch, episodes, successes = self.collector.collect(
                mu.behaviour, self.n_steps, on_step=self._progress.advance
            )
        self.num_timesteps += batch.size
        self.episodes.extend(episodes)
        self.successes.extend(successes)
        callback.update_locals(locals())
        callback.on_rollout_end()
        stats.batch = batch
        return batch

    def _psi(
        self, mu: Proposal, pi_k: dict[str, Agent], batch: RolloutBatch, order: Sequence[str] | None,
        stats: IterationStats,
    ) -> dict[str, Agent]:  # fmt: skip
        """pi^{k+1} = psi(mu, pi^k) on the real batch (``pi_k`` updated in place, the critic fitted), then
        the normalization statistics of the next iteration."""
        with self._progress.phase("update"), timed(stats.times, "real_update"):
            self.models, stats.update = update_in_place(
                pi_k, self.critic, batch, self._update_config(mu), self.rng, order=order
            )
        if self.normalizer is not None:
            self.normalizer.update(batch.env_batch)
        return self.models

    @property
    def lookahead_logs(self) -> dict[str, float]:
        """The last iteration's ``lookahead/`` values: the lookahead's (twin, kl_gain, scale, ...) and
        the diagnostics' (step_cosine, scale_star and, when measured, the noise floor)."""
        return self.last_iteration.lookahead_logs

    @property
    def times(self) -> dict[str, float]:
        """Wall time of each phase of the last iteration, in seconds."""
        return self.last_iteration.times

    def _set_progress(self, end: int) -> None:
        """SB3's schedule clock: progress remaining goes 1 -> 0 over the current ``learn`` call's end."""
        for model in self.models.values():
            model.num_timesteps = self.num_timesteps
            model._current_progress_remaining = 1.0 - self.num_timesteps / end

    def _init_callback(self, callback: Any) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        elif callback is None or not isinstance(callback, BaseCallback):
            if callback is not None and not callable(callback):
                raise TypeError(f"callback must be a BaseCallback, a list of them or a callable, got {callback!r}")
            callback = ConvertCallback(callback)
        callback.init_callback(self)
        return callback

    def get_env(self) -> VectorEnv:
        """The training envs (what SB3 callbacks see as ``training_env``)."""
        return self.vec_env

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, n_episodes: int = 10, deterministic: bool = True, seed: int | None = None) -> dict[str, Any]:
        """Play ``n_episodes`` fresh episodes with the current policies (training is not disturbed).

        :param seed: episode ``k`` is seeded ``seed + k`` (default: the trainer's seed).
        :return: ``{"mean_return", "std_return", "returns", "mean_length", "lengths"}``, plus
            ``"success_rate"`` when the env reports success.
        """
        check_positive("n_episodes", n_episodes, integer=True)
        seed = self.seed if seed is None else seed
        with torch_threads(self.threads):
            return evaluate_policies(
                self.models,
                self.env_id,
                n_episodes,
                deterministic,
                seed,
                batched_actors=self.batched_actors,
                normalizer=self.normalizer,
                **self.env_kwargs,
            )

    # ------------------------------------------------------------------ checkpoints
    def _config(self) -> dict[str, Any]:
        return dict(
            env=self.env_id,
            algo=self.algo,
            n_envs=self.n_envs,
            n_steps=self.n_steps,
            gamma=self.on_policy_config.gamma,
            gae_lambda=self.on_policy_config.gae_lambda,
            fixed_order=self.fixed_order,
            mean_bound_coef=self.on_policy_config.mean_bound_coef,
            lookahead=None if self.lookahead_config is None else self.lookahead_config.to_dict(),
            critic_kwargs=(
                None if self.critic is None else {k: v for k, v in self.critic.config.items() if k != "state_dim"}
            ),
            env_kwargs=self.env_kwargs,
            vec=self.vec.to_dict(),
            seed=self.seed,
            log_dir=self.log_dir,
            log_formats=list(self.log_formats),
            verbose=self.verbose,
            stats_window_size=self.stats_window_size,
            nan_checkpoint=self.nan_checkpoint,
            batched_actors=self.batched_actors,
            normalize_observations=self.normalizer is not None and self.normalizer.observations,
            normalize_reward=self.normalizer is not None and self.normalizer.reward,
            clip_observations=self.clip_observations,
            clip_reward=self.clip_reward,
            threads=self.threads,
        )

    def save(self, path: str | os.PathLike, keep: int | None = None) -> Path:
        """Write a resumable checkpoint directory atomically, with a manifest of sizes and SHA-256
        checksums (:func:`marl_lookahead.checkpoint.write_checkpoint`): every part of
        :func:`~marl_lookahead.algos.state.trainer_parts`.

        Contents: ``<agent>.zip`` per agent (plain SB3, ``num_timesteps`` set), ``critic.pt`` (weights,
        optimizer, value-norm statistics; not for IPPO), ``rng.pt``, ``trainer.json``, the episodes in
        progress (``collector.npz``: current observations, states and episode counters;
        ``env_states.json``: each env copy's snapshot, null when the env has no ``get_env_state``)
        and, with the learned lookahead twin, ``buffer.npz``, ``dynamics.pt`` and ``twin.pt``. The
        agents' settings are also written as JSON (``agents.json``), so :meth:`load` reads every file
        without unpickling (JSON, npz or ``torch.load(weights_only=True)``; of the SB3 zips only the
        ``.pth`` tensors).

        :param keep: afterwards keep only the ``keep`` newest checkpoints next to ``path`` (by name).
        """
        return state.save_trainer(self, path, keep=keep)

    @classmethod
    def load(
        cls, path: str | os.PathLike, device: str = "cpu", *, trust_pickle: bool = False, **overrides: Any
    ) -> Trainer:
        """Rebuild a trainer from :meth:`save` so that training continues as if never interrupted.

        Weights, optimizers, value norm, RNG streams, counters, the lookahead's buffer and model, and
        the episodes in progress all resume exactly. Envs without ``get_env_state``/``set_env_state``
        cannot resume mid-episode: they are reset (with a warning) and their episodes restart.

        :param overrides: any of ``vec`` (a mapping of :class:`VecConfig` fields changes those of the saved
            transport, a ``VecConfig`` replaces it), ``log_dir``, ``log_formats``, ``verbose``,
            ``nan_checkpoint``, ``threads``. Checkpoints of older versions, with the transport as flat
            keys (``vec_backend``, ``step_timeout``, ...), load too, and those keys are overrides as well.
        :param trust_pickle: load a checkpoint without ``agents.json`` (written by an older version) by
            unpickling its SB3 zips, which runs any code they hold: only for checkpoints you trust.
        :raises CheckpointError: the checkpoint is partial or corrupt (its manifest does not verify).
        :raises UnsafeCheckpointError: it has no ``agents.json`` and ``trust_pickle`` is False.
        """
        return state.load_trainer(cls, path, device, overrides, trust_pickle)

    def close(self) -> None:
        """Close the envs (the oracle's copies too)."""
        self.vec_env.close()
        self.forecast.close()

    def __enter__(self) -> Trainer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
