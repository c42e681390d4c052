"""The trainer's state, declared once.

:func:`trainer_parts` lists every part of a :class:`~marl_lookahead.algos.Trainer` that defines where
training is (policies, critic, lookahead, counters, envs, RNG streams) as a :class:`Part`: a name, an
in-memory ``state_dict`` / ``load_state_dict`` pair and, for checkpoints, ``write(folder)`` /
``read(folder)``. The last-good snapshot taken before each iteration, the return to it on a non-finite
value, :meth:`Trainer.save` and :meth:`Trainer.load` are loops over that one list
(:func:`snapshot`, :func:`restore`, :func:`save_trainer`, :func:`load_trainer`).

A checkpoint directory holds ``<agent>.zip`` per agent (plain SB3) with ``agents.json`` (their settings
as JSON, :mod:`~marl_lookahead.algos.agent_record`: loading unpickles nothing), ``critic.pt``, ``rng.pt``,
``trainer.json`` (config and counters), ``collector.npz`` and ``env_states.json`` (the episodes in
progress), with the learned lookahead twin ``buffer.npz``, ``dynamics.pt`` and ``twin.pt`` and, with
normalization, ``normalizer.npz`` (its statistics) and ``policies.pt`` (the policies' own weights, on
normalized observations: the zips have the normalization folded in and act on raw observations).
"""

from __future__ import annotations

import copy
import json
import os
import pickle
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

from marl_lookahead.algos.agent_record import load_agents, write_agents
from marl_lookahead.algos.lookahead_config import LookaheadConfig
from marl_lookahead.algos.normalization import raw_observation_models
from marl_lookahead.algos.update import NonFiniteError
from marl_lookahead.algos.utils import from_json, to_json
from marl_lookahead.checkpoint import CheckpointError, verify_checkpoint, write_checkpoint
from marl_lookahead.envs.errors import NonFiniteEnvError
from marl_lookahead.envs.vec_config import nest_legacy_keys

if TYPE_CHECKING:
    from marl_lookahead.algos.trainer import Trainer

CHECKPOINT_VERSION = 1
CONFIG_FILE, RNG_FILE, CRITIC_FILE = "trainer.json", "rng.pt", "critic.pt"
COLLECTOR_FILE, ENV_STATES_FILE = "collector.npz", "env_states.json"
NORMALIZER_FILE, POLICIES_FILE = "normalizer.npz", "policies.pt"
LOADABLE_OVERRIDES = ("vec", "log_dir", "log_formats", "verbose", "nan_checkpoint", "threads")


@dataclass(frozen=True)
class Part:
    """One part of the trainer's state.

    :param name: its key in a snapshot.
    :param state_dict: returns its current value (deep-copied by :func:`snapshot`).
    :param load_state_dict: puts a ``state_dict`` value back.
    :param write: writes it into a checkpoint folder (None: another part's file or the SB3 zips hold it).
    :param read: restores it from a checkpoint folder written by ``write`` (None: rebuilt by the
        constructor, as the SB3 models are).
    """

    name: str
    state_dict: Callable[[], Any]
    load_state_dict: Callable[[Any], None]
    write: Callable[[Path], None] | None = None
    read: Callable[[Path], None] | None = None


def trainer_parts(trainer: Trainer) -> list[Part]:
    """The parts of ``trainer``'s state, in the order they are restored (the torch RNG last: loading
    the SB3 models reseeds it)."""
    parts = [_policies(trainer)]
    if trainer.critic is not None:
        critic = trainer.critic
        parts.append(Part(
            "critic", critic.checkpoint, critic.restore,
            write=lambda folder: th.save(critic.checkpoint(), folder / CRITIC_FILE),
            read=lambda folder: critic.restore(th.load(folder / CRITIC_FILE, weights_only=True)),
        ))  # fmt: skip
    if trainer.normalizer is not None:
        parts.append(_normalizer(trainer))
    forecast = trainer.forecast
    parts.append(
        Part("lookahead", forecast.state_dict, forecast.load_state_dict, write=forecast.write, read=forecast.read)
    )
    parts += [_counters(trainer), _envs(trainer), _rngs(trainer)]
    return parts


def _policies(trainer: Trainer) -> Part:
    def state_dict() -> dict[str, Any]:
        return {a: (m.policy.state_dict(), m.policy.optimizer.state_dict()) for a, m in trainer.models.items()}

    def load_state_dict(state: dict[str, Any]) -> None:
        for agent, (weights, optimizer) in state.items():
            trainer.models[agent].policy.load_state_dict(weights)
            trainer.models[agent].policy.optimizer.load_state_dict(optimizer)

    def write(folder: Path) -> None:
        for model in trainer.models.values():
            model.num_timesteps = trainer.num_timesteps
        write_agents(raw_observation_models(trainer.models, trainer.normalizer), folder)

    return Part("policies", state_dict, load_state_dict, write=write)


def _normalizer(trainer: Trainer) -> Part:
    """The normalization statistics (``normalizer.npz``) and, as the zips hold the policies with the
    normalization folded in, the policies' own weights (``policies.pt``), read back over the zips'."""
    normalizer = trainer.normalizer

    def write(folder: Path) -> None:
        np.savez(folder / NORMALIZER_FILE, **normalizer.state_dict())
        if normalizer.observations:
            th.save({agent: m.policy.state_dict() for agent, m in trainer.models.items()}, folder / POLICIES_FILE)

    def read(folder: Path) -> None:
        names = (NORMALIZER_FILE,) + ((POLICIES_FILE,) if normalizer.observations else ())
        missing = [name for name in names if not (folder / name).is_file()]
        if missing:
            raise FileNotFoundError(f"checkpoint {folder} is incomplete: missing {missing} (normalization is on)")
        with np.load(folder / NORMALIZER_FILE, allow_pickle=False) as arrays:
            normalizer.load_state_dict(dict(arrays))
        if normalizer.observations:
            for agent, weights in th.load(folder / POLICIES_FILE, weights_only=True).items():
                trainer.models[agent].policy.load_state_dict(weights)

    return Part("normalizer", normalizer.state_dict, normalizer.load_state_dict, write=write, read=read)


def _counters(trainer: Trainer) -> Part:
    """Steps, iterations and the episode statistics, saved in ``trainer.json`` beside the config."""

    def state_dict() -> dict[str, Any]:
        return dict(
            num_timesteps=trainer.num_timesteps,
            iteration=trainer.iteration,
            episodes=list(trainer.episodes),
            successes=list(trainer.successes),
        )

    def load_state_dict(state: dict[str, Any]) -> None:
        trainer.num_timesteps, trainer.iteration = state["num_timesteps"], state["iteration"]
        trainer.episodes.clear()
        trainer.episodes.extend(tuple(e) for e in state["episodes"])
        trainer.successes.clear()
        trainer.successes.extend(state.get("successes", []))

    def write(folder: Path) -> None:
        (folder / CONFIG_FILE).write_text(_trainer_json(trainer))

    def read(folder: Path) -> None:
        saved = json.loads((folder / CONFIG_FILE).read_text())
        load_state_dict(saved)
        trainer.critic_from_agents = saved.get("critic_from_agents", {})  # now explicit in critic_kwargs

    return Part("counters", state_dict, load_state_dict, write=write, read=read)


def _trainer_json(trainer: Trainer) -> str:
    state = dict(
        version=CHECKPOINT_VERSION,
        config=trainer._config(),
        agents=list(trainer.models),
        agent_classes={agent: type(model).__name__ for agent, model in trainer.models.items()},
        **_counters(trainer).state_dict(),
        critic_from_agents=trainer.critic_from_agents,  # record only: config's critic_kwargs hold them
    )
    try:
        return json.dumps(state, indent=2)
    except TypeError as error:
        raise TypeError(f"the trainer config must be JSON-serializable to save it (env_kwargs?): {error}") from None


def _envs(trainer: Trainer) -> Part:
    """Where the episodes in progress are: the collector's arrays and each env copy's snapshot (None
    when the env has no ``get_env_state``: then a snapshot is not restored and a checkpoint's load
    resets the envs, with a warning)."""

    def state_dict() -> dict[str, Any]:
        try:
            envs = trainer.vec_env.get_env_states()
        except ValueError:  # the env has no get_env_state()
            envs = None
        return {"collector": trainer.collector.state_dict(), "envs": envs}

    def load_state_dict(state: dict[str, Any]) -> None:
        if state["envs"] is not None:
            _resume_envs(trainer, state)

    def write(folder: Path) -> None:
        state = state_dict()
        np.savez(folder / COLLECTOR_FILE, **state["collector"])
        envs = None if state["envs"] is None else [to_json(snapshot) for snapshot in state["envs"]]
        (folder / ENV_STATES_FILE).write_text(json.dumps(envs))

    def read(folder: Path) -> None:
        envs = json.loads((folder / ENV_STATES_FILE).read_text())
        with np.load(folder / COLLECTOR_FILE, allow_pickle=False) as collector:
            state = {
                "collector": dict(collector),
                "envs": None if envs is None else [from_json(snapshot) for snapshot in envs],
            }
        _resume_envs(trainer, state)

    return Part("envs", state_dict, load_state_dict, write=write, read=read)


def _resume_envs(trainer: Trainer, state: dict[str, Any]) -> None:
    if state["envs"] is None:
        warnings.warn(
            f"{trainer.env_id} has no get_env_state()/set_env_state(): the envs are reset and the "
            "episodes in progress at the checkpoint restart (resume is exact only at episode ends)",
            stacklevel=5,
        )
        trainer.collector.reset(None if trainer.seed is None else trainer.seed + trainer.num_timesteps)
        return
    trainer.vec_env.set_env_states(state["envs"])
    trainer.collector.load_state_dict(state["collector"])


def _rngs(trainer: Trainer) -> Part:
    """The torch global RNG (action sampling), the trainer's numpy RNG (HAPPO order, minibatches) and
    the probes' own RNG (the noise floor's updates; saved as ``"diagnostics"``)."""

    def state_dict() -> dict[str, Any]:
        return {
            "torch": th.get_rng_state(),
            "numpy": trainer.rng.bit_generator.state,
            "diagnostics": trainer.probes.rng.bit_generator.state,
        }

    def load_state_dict(state: dict[str, Any]) -> None:
        trainer.rng.bit_generator.state = state["numpy"]
        if "diagnostics" in state:  # a checkpoint of a run without a lookahead config may lack it
            trainer.probes.rng.bit_generator.state = state["diagnostics"]
        th.set_rng_state(state["torch"])

    def write(folder: Path) -> None:
        th.save(state_dict(), folder / RNG_FILE)

    def read(folder: Path) -> None:
        load_state_dict(th.load(folder / RNG_FILE, weights_only=True))

    return Part("rng", state_dict, load_state_dict, write=write, read=read)


def snapshot(parts: Sequence[Part]) -> dict[str, Any]:
    """An in-memory copy of every part (the lookahead's buffer is only added to after the update, so
    the forecast part leaves it out)."""
    return copy.deepcopy({part.name: part.state_dict() for part in parts})


def restore(parts: Sequence[Part], state: dict[str, Any]) -> None:
    """Put a :func:`snapshot` back."""
    for part in parts:
        part.load_state_dict(state[part.name])


def save_trainer(trainer: Trainer, path: str | os.PathLike, keep: int | None = None) -> Path:
    """:meth:`Trainer.save`: every part's ``write`` into a checkpoint directory written atomically."""
    for agent in trainer.models:
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", agent):
            raise ValueError(f"agent name {agent!r} cannot be a file name; use letters, digits, _ . -")
    _trainer_json(trainer)  # a config that is not JSON-serializable fails before anything is written
    parts = trainer_parts(trainer)

    def write(folder: Path) -> None:
        for part in parts:
            if part.write is not None:
                part.write(folder)

    return write_checkpoint(path, write, keep=keep)


def load_trainer(
    cls: type[Trainer], path: str | os.PathLike, device: str, overrides: dict[str, Any], trust_pickle: bool = False
) -> Trainer:
    """:meth:`Trainer.load`: a trainer built from the checkpoint's config and agent records
    (:func:`~marl_lookahead.algos.agent_record.load_agents`), then every part's ``read``."""
    path = Path(path)
    overrides = nest_legacy_keys(overrides)
    bad = sorted(set(overrides) - set(LOADABLE_OVERRIDES))
    if bad:
        raise ValueError(f"Trainer.load cannot override {bad}; allowed: {list(LOADABLE_OVERRIDES)}")
    verify_checkpoint(path)
    if not (path / CONFIG_FILE).is_file():
        raise FileNotFoundError(f"{path} is not a Trainer checkpoint: {CONFIG_FILE} is missing")
    state = json.loads((path / CONFIG_FILE).read_text())
    if state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {state.get('version')} is not {CHECKPOINT_VERSION}")
    config = nest_legacy_keys(state["config"])  # the transport as flat keys (older versions)
    if isinstance(overrides.get("vec"), Mapping):  # fields of the saved transport
        overrides["vec"] = {**config.get("vec", {}), **overrides["vec"]}
    config.update(overrides)
    saved = config.get("lookahead")  # flat (written before the config's groups) or nested
    config["lookahead"] = LookaheadConfig.from_dict(saved) if saved else False
    models = load_agents(path, state["agents"], state.get("agent_classes", {}), device, trust_pickle)
    try:
        trainer = cls(config.pop("env"), models, device=device, **config)
    except (ValueError, TypeError) as error:
        raise ValueError(f"checkpoint {path} does not fit env {state['config']['env']!r}: {error}") from error
    for part in trainer_parts(trainer):
        if part.read is not None:
            try:
                part.read(path)
            except pickle.UnpicklingError as error:
                first = (str(error).strip().splitlines() or [type(error).__name__])[0]
                trainer.close()
                raise CheckpointError(
                    f"checkpoint {path}: the {part.name} files hold more than tensors and plain values "
                    f"(torch.load(weights_only=True) refused them: {first})",
                    path,
                    [f"{part.name}: {first}"],
                ) from None
    return trainer


def stop_on_non_finite(trainer: Trainer, error: NonFiniteError | NonFiniteEnvError, last_good: dict[str, Any]) -> None:
    """Go back to ``last_good`` (a :func:`snapshot`), save it and raise :class:`NonFiniteError` naming
    the agent (or ``env <index>``) and the iteration."""
    restore(trainer_parts(trainer), last_good)
    target = trainer.nan_checkpoint or os.path.join(trainer.log_dir or os.getcwd(), "nan_checkpoint")
    trainer.save(target)
    failed = trainer.iteration + 1  # 1-based, like time/iterations
    raise NonFiniteError(
        f"training stopped in iteration {failed} (after {trainer.num_timesteps} good steps): {error}; "
        f"the last good state is saved in {target}",
        error.agent if isinstance(error, NonFiniteError) else f"env {error.index}",
        failed,
        target,
    ) from error
