"""Reference hyperparameters per task, kept as YAML under ``marl_lookahead/configs/``."""

from __future__ import annotations

import copy
from functools import cache
from importlib import resources
from typing import Any

import yaml

from marl_lookahead.algos.critic import ACTIVATIONS
from marl_lookahead.algos.update import ALGOS

CONFIG_FILES = ("mamujoco.yaml", "toy.yaml", "discrete.yaml")


def presets(env_id: str, algo: str = "happo", regime: str | None = None) -> dict[str, dict[str, Any]]:
    """The preset for ``env_id``: ``{"ppo": agent_models kwargs, "trainer": Trainer kwargs,
    "lookahead": LookaheadConfig kwargs}``.

    :param regime: a named set of overrides from the preset file's ``regimes``, applied to plain and
        lookahead runs alike (:func:`preset_regimes` lists a task's). MA-MuJoCo has ``"harl"`` (HARL's
        tuned values for the task, no overrides) and ``"grl2"`` (the lookahead authors' settings: 5
        epochs x 40 minibatches, clip 0.2, 5 lookahead epochs; 400 x 10 model rollouts where they have
        800 x 10, to stay within 2x a plain iteration). None: the task's default regime
        (:func:`default_regime`): ``"grl2"`` on the six suite tasks (HalfCheetah 2x3/3x2, Ant 2x4/4x2,
        Walker2d 2x3 with learning rate 5e-4, Hopper 3x1), with observation normalization and reward
        scaling on all but Walker2d,
        as a HAPPO screen measured best (benchmarks/RESULTS.md, "Preset screen"); ``"harl"`` on the other
        MA-MuJoCo tasks; the toy and discrete tasks have no regimes. A task may refine a regime for itself
        (its ``regimes:`` entry in the file); ``"harl"`` is never refined. The lookahead part is grl2's
        twin on the suite tasks except Ant 2x4 and Walker2d 2x3, whose grl2 takes the twin-free variant
        (``forecast="last_step"``, ``lookahead_scale=-1``: collect with pi^{k-1}), which the suite
        (benchmarks/RESULTS.md) measured better there; HalfCheetah 2x3's twin pass is a cheaper one (100 x 10
        model rollouts, 1 lookahead epoch, 20 fit steps per refit), measured as good there at 1M steps.

    >>> cfg = presets("mamujoco/HalfCheetah-2x3-v0", algo="happo")  # grl2; regime="harl" for HARL's
    >>> models = agent_models("mamujoco/HalfCheetah-2x3-v0", **cfg["ppo"])
    >>> trainer = Trainer("mamujoco/HalfCheetah-2x3-v0", models, **cfg["trainer"])
    >>> lookahead = LookaheadConfig.from_dict(cfg["lookahead"])  # Trainer(..., lookahead=lookahead)
    """
    if algo not in ALGOS:
        raise ValueError(f"algo={algo!r} is not allowed; use one of {ALGOS}")
    preset = _preset(env_id, regime)
    preset["trainer"]["algo"] = algo
    policy_kwargs = preset["ppo"].get("policy_kwargs", {})
    if "activation_fn" in policy_kwargs:
        policy_kwargs["activation_fn"] = ACTIVATIONS[policy_kwargs["activation_fn"]]
    return preset


def lookahead_preset(env_id: str, regime: str | None = None) -> dict[str, Any]:
    """The ``lookahead`` part of ``env_id``'s preset under ``regime`` (see :func:`presets`; ``{}`` for
    envs without a preset when ``regime`` is None)."""
    if regime is None and env_id not in _tasks():
        return {}
    return _preset(env_id, regime)["lookahead"]


def preset_envs() -> list[str]:
    """The env ids that have a preset."""
    return sorted(_tasks())


def preset_regimes(env_id: str) -> list[str]:
    """The regimes ``presets(env_id, regime=...)`` takes (those of the task's preset file)."""
    return sorted(_task(env_id)["regimes"])


def default_regime(env_id: str) -> str | None:
    """The regime ``presets(env_id)`` applies (None: the task's values as they stand)."""
    return _task(env_id)["regime"]


def _preset(env_id: str, regime: str | None) -> dict[str, dict[str, Any]]:
    task = _task(env_id)
    if regime is not None and regime not in task["regimes"]:
        allowed = (
            f"use None (its default, {task['regime']!r}) or one of {sorted(task['regimes'])}"
            if task["regimes"]
            else "it has no regimes: use None"
        )
        raise ValueError(f"regime={regime!r} is not allowed for {env_id!r}; {allowed}")
    name = task["regime"] if regime is None else regime
    return _merge(task["preset"], task["regimes"][name] if name is not None else {})


def _task(env_id: str) -> dict[str, Any]:
    tasks = _tasks()
    if env_id not in tasks:
        raise ValueError(f"no preset for env {env_id!r}; presets exist for {sorted(tasks)}")
    return tasks[env_id]


@cache
def _tasks() -> dict[str, dict[str, Any]]:
    """``{env_id: {"preset": the file's defaults with the task's entry applied, "regimes": the file's
    regimes with the task's own ``regimes:`` overrides applied, "regime": the task's default regime}}``;
    ``regime:`` in the file's defaults or the task's entry names the default (none: None)."""
    tasks = {}
    for name in CONFIG_FILES:
        data = yaml.safe_load((resources.files("marl_lookahead") / "configs" / name).read_text())
        regimes = data.get("regimes") or {}
        for env_id, overrides in data["tasks"].items():
            preset = _merge(data["defaults"], overrides or {})
            default, own = preset.pop("regime", None), preset.pop("regimes", {})
            for regime in ([default] if default is not None else []) + list(own):
                if regime not in regimes:
                    known = sorted(regimes)
                    raise ValueError(f"configs/{name}: {env_id} names regime {regime!r}; its regimes: {known}")
            task_regimes = {regime: _merge(values, own.get(regime, {})) for regime, values in regimes.items()}
            tasks[env_id] = {"preset": preset, "regimes": task_regimes, "regime": default}
    return tasks


def _merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` applied recursively (neither is modified)."""
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        nested = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = _merge(out[key], value) if nested else copy.deepcopy(value)  # never shares the cached tables
    return out
