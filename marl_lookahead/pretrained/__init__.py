"""Policies this project trained itself, shipped as package data (one folder per policy).

A folder holds one SB3 zip per agent (``PPO.load(path).predict(obs)`` works with SB3 alone; the
optimizer state is left out to keep each zip a few hundred KB) and ``info.yaml``: the env id, the
algorithm, the training steps and seed, the command that trained it and its evaluation return.

>>> models, info = load("halfcheetah-2x3-happo")
>>> info["env"]
'mamujoco/HalfCheetah-2x3-v0'
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

INFO = "info.yaml"


def names() -> list[str]:
    """The shipped policies."""
    root = resources.files(__name__)
    return sorted(p.name for p in root.iterdir() if p.is_dir() and (p / INFO).is_file())


def info(name: str) -> dict[str, Any]:
    """The ``info.yaml`` of the shipped policy ``name``."""
    if name not in names():
        raise ValueError(f"no shipped policy {name!r}; shipped: {names()}")
    return yaml.safe_load((resources.files(__name__) / name / INFO).read_text())


def load(name: str, device: str = "cpu") -> tuple[dict[str, Any], dict[str, Any]]:
    """``({agent: SB3 model}, info)`` of the shipped policy ``name``."""
    from marl_lookahead.algos.agent_record import AGENT_CLASSES

    meta = info(name)
    folder = resources.files(__name__) / name
    models = {}
    for agent, cls in meta["agents"].items():
        with resources.as_file(folder / f"{agent}.zip") as path:
            models[agent] = AGENT_CLASSES[cls].load(path, device=device)
    return models, meta


def export(models: Mapping[str, Any], out: str | Path, meta: Mapping[str, Any]) -> Path:
    """Write ``models`` as a shipped policy folder ``out``: slim zips (fresh, empty optimizer state) and
    ``info.yaml`` holding ``meta`` plus each agent's class. The models' own optimizers are not changed.

    ``models`` must act on the env's raw observations: a run's saved zips do; a live trainer's models with
    observation normalization do not (pass ``normalization.raw_observation_models(trainer.models,
    trainer.normalizer)`` instead)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    agents = {}
    for agent, model in models.items():
        policy = model.policy
        trained = policy.optimizer
        policy.optimizer = policy.optimizer_class(
            policy.parameters(), lr=trained.param_groups[0]["lr"], **policy.optimizer_kwargs
        )
        try:
            model.save(out / f"{agent}.zip")
        finally:
            policy.optimizer = trained
        agents[agent] = type(model).__name__
    (out / INFO).write_text(yaml.safe_dump({**dict(meta), "agents": agents}, sort_keys=False))
    return out
