"""Sweep specs: the keys of a spec, their checks and the :class:`Trial` s a spec stands for.

A spec is a grid of envs x algos x seeds x config overrides (:data:`SPEC_KEYS`); :func:`check_spec`
fills in its defaults and refuses anything wrong in one line, :func:`trials` turns it into one full run
config (:mod:`marl_lookahead.run_config`) per trial. :mod:`marl_lookahead.sweep` runs them.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from marl_lookahead import run_config
from marl_lookahead.run_checks import MAX_STEPS

BACKENDS = ("ray", "local")
SPEC_KEYS = {
    "name": "name of the sweep directory under storage (default: 'sweep')",
    "storage": "folder holding the sweep directory (default: runs/sweeps; shared by all nodes on a cluster)",
    "envs": "registered env ids (list)",
    "algos": "algos: ippo, mappo, happo, lookahead-<algo>, lookahead-<algo>+<variant>",
    "variants": "{name: LookaheadConfig overrides} for lookahead-<algo>+<name>",
    "seeds": "an integer N (seeds 0..N-1) or a list of seeds",
    "steps": "env steps per trial",
    "preset": "null, 'paper' (each env's reference hyperparameters) or a regime every env has ('harl', 'grl2')",
    "config": "run config keys applied to every trial (see marl_lookahead.runs)",
    "grid": "{dotted run config key: [values]}: every combination is its own group",
    "eval": "{every: env steps between evaluations, episodes: per evaluation}",
    "checkpoint_every": "env steps between checkpoints (default: eval.every, else steps / 10)",
    "keep_checkpoints": "newest periodic checkpoints kept per trial (default 3)",
    "resources": "{cpu: CPUs per trial (also its torch threads), gpu: GPUs per trial} (default {cpu: 1, gpu: 0})",
    "max_failures": "restarts of a failed trial from its newest checkpoint (default 2)",
    "backend": "'ray' (default) or 'local'",
    "address": "Ray cluster address ('auto', 'ray://host:10001', ...); default RAY_ADDRESS, else embedded",
    "num_cpus": "CPUs of the embedded Ray (default: all of this machine)",
    "workers": "trials at once on the local backend (default: CPUs / resources.cpu)",
}
BASE_ALGOS = ("ippo", "mappo", "happo")
MAX_TRIALS = 10_000  # trials of one sweep (seeds x envs x algos x grid combinations)
EXECUTION_KEYS = ("backend", "address", "num_cpus", "workers")  # where a sweep runs, not what it computes


class SweepSpecError(ValueError):
    """A sweep spec that cannot run (unknown key, env or algo; bad value; resources beyond the cluster)."""


@dataclass(frozen=True)
class Trial:
    """One run of the sweep: ``config`` (a full run config) trained in ``run_dir``."""

    env: str
    label: str  # the group: the algo kind, plus the grid values
    seed: int
    config: dict[str, Any]
    run_dir: str


# ---------------------------------------------------------------------- the spec
def load_spec(path: str | Path) -> dict[str, Any]:
    """Read a YAML sweep spec (``name`` defaults to the file's stem)."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise SweepSpecError(f"cannot read sweep spec {path}: {error}") from None
    if not isinstance(data, Mapping):
        raise SweepSpecError(f"sweep spec {path} must be a mapping of keys to values, got {type(data).__name__}")
    return {"name": Path(path).stem, **data}


def check_spec(spec: Mapping[str, Any]) -> dict[str, Any]:
    """The spec with its defaults filled in; anything wrong raises :class:`SweepSpecError` (one line)."""
    if not isinstance(spec, Mapping):
        raise SweepSpecError(f"a sweep spec must be a mapping, got {type(spec).__name__}")
    unknown = sorted(str(k) for k in spec if k not in SPEC_KEYS)
    if unknown:
        raise SweepSpecError(f"unknown sweep spec key(s) {unknown}; known keys: {', '.join(SPEC_KEYS)}")
    for key in ("envs", "algos", "steps"):
        if key not in spec:
            raise SweepSpecError(f"sweep spec needs {key!r} ({SPEC_KEYS[key]})")
    out = copy.deepcopy(dict(spec))
    out.setdefault("name", "sweep")
    out.setdefault("storage", "runs/sweeps")
    name = out["name"]
    _check(
        out,
        "name",
        isinstance(name, str) and name not in ("", ".", "..") and not set(name) & {"/", "\\", "\0"},
        "one path component (a non-empty string without '/', not '.' or '..')",
    )
    for key in ("envs", "algos"):
        if isinstance(out[key], str):
            out[key] = [out[key]]
        if not (isinstance(out[key], list) and out[key] and all(isinstance(v, str) for v in out[key])):
            raise SweepSpecError(f"sweep spec {key!r} must be a non-empty list of strings, got {spec[key]!r}")
    from marl_lookahead.envs.registry import spec as env_spec

    for env in out["envs"]:
        try:
            env_spec(env)
        except ValueError as error:
            raise SweepSpecError(f"sweep spec 'envs': {error}") from None
    out.setdefault("variants", {})
    _check(out, "variants", isinstance(out["variants"], Mapping), "a mapping {name: LookaheadConfig overrides}")
    for kind in out["algos"]:
        algo, lookahead, variant = parse_kind(kind)
        if algo not in BASE_ALGOS or (variant is not None and (not lookahead or variant not in out["variants"])):
            raise SweepSpecError(
                f"sweep spec 'algos': {kind!r} is not allowed; use {', '.join(BASE_ALGOS)}, lookahead-<algo> "
                f"or lookahead-<algo>+<a 'variants' key> (variants: {sorted(out['variants'])})"
            )
    seeds = out.setdefault("seeds", 1)
    if _is_int(seeds) and seeds > MAX_TRIALS:
        raise SweepSpecError(f"sweep spec 'seeds' {seeds} is more seeds than a sweep may have ({MAX_TRIALS} trials)")
    if _is_int(seeds) and seeds >= 1:
        out["seeds"] = list(range(seeds))
    elif not (isinstance(seeds, list) and seeds and all(_is_int(s) for s in seeds) and len(set(seeds)) == len(seeds)):
        raise SweepSpecError(
            f"sweep spec 'seeds' must be a positive integer or a list of distinct integers, got {seeds!r}"
        )
    steps_ok = _is_int(out["steps"]) and 1 <= out["steps"] <= MAX_STEPS
    _check(out, "steps", steps_ok, f"an integer in [1, {MAX_STEPS}]")
    out.setdefault("preset", None)
    _check(out, "preset", out["preset"] is None or isinstance(out["preset"], str), "null, 'paper' or a regime name")
    for env in out["envs"] if out["preset"] is not None else ():
        try:
            run_config.preset_regime(env, out["preset"])
        except ValueError as error:  # no preset for env, or not one of its names
            raise SweepSpecError(f"sweep spec 'preset': {error}") from None
    out.setdefault("config", {})
    _check(out, "config", isinstance(out["config"], Mapping), "a mapping of run config keys")
    out.setdefault("grid", {})
    grid_ok = isinstance(out["grid"], Mapping) and all(isinstance(v, list) and v for v in out["grid"].values())
    _check(out, "grid", grid_ok, "a mapping {dotted run config key: non-empty list of values}")
    _check(out, "eval", isinstance(out.get("eval") or {}, Mapping), "a mapping {every: ..., episodes: ...}")
    evaluation = {"every": 0, "episodes": run_config.DEFAULT_EVAL_EPISODES, **(out.get("eval") or {})}
    bad_eval = sorted(set(evaluation) - {"every", "episodes"})
    _check(
        out,
        "eval",
        not bad_eval
        and _is_int(evaluation["every"])
        and evaluation["every"] >= 0
        and _is_int(evaluation["episodes"])
        and evaluation["episodes"] >= 1,
        "{every: integer >= 0, episodes: positive integer}",
    )
    out["eval"] = evaluation
    out.setdefault("checkpoint_every", evaluation["every"] or max(1, out["steps"] // 10))
    out.setdefault("keep_checkpoints", run_config.DEFAULT_KEEP)
    _check(out, "resources", isinstance(out.get("resources") or {}, Mapping), "a mapping {cpu: ..., gpu: ...}")
    resources = {"cpu": 1, "gpu": 0, **(out.get("resources") or {})}
    _check(
        out,
        "resources",
        set(resources) <= {"cpu", "gpu"}
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 for v in resources.values()),
        "{cpu: number >= 0, gpu: number >= 0}",
    )
    out["resources"] = resources
    out.setdefault("max_failures", 2)
    _check(out, "max_failures", _is_int(out["max_failures"]) and out["max_failures"] >= 0, "an integer >= 0")
    out.setdefault("backend", "ray")
    _check(out, "backend", out["backend"] in BACKENDS, f"one of {BACKENDS}")
    out.setdefault("address", None)
    _check(out, "address", out["address"] is None or isinstance(out["address"], str), "null or a string")
    out.setdefault("num_cpus", None)
    _check(
        out,
        "num_cpus",
        out["num_cpus"] is None or _is_int(out["num_cpus"]) and out["num_cpus"] >= 1,
        "null or a positive integer",
    )
    out.setdefault("workers", None)
    _check(
        out,
        "workers",
        out["workers"] is None or _is_int(out["workers"]) and out["workers"] >= 1,
        "null or a positive integer",
    )
    n_trials = len(out["seeds"]) * len(out["envs"]) * len(out["algos"]) * math.prod(map(len, out["grid"].values()))
    if n_trials > MAX_TRIALS:
        raise SweepSpecError(f"sweep spec has {n_trials} trials (seeds x envs x algos x grid), more than {MAX_TRIALS}")
    trials(out)  # every trial's run config must validate
    return out


def _check(spec: Mapping[str, Any], key: str, ok: bool, allowed: str) -> None:
    if not ok:
        raise SweepSpecError(f"sweep spec {key!r} must be {allowed}, got {spec.get(key)!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse_kind(kind: str) -> tuple[str, bool, str | None]:
    """``"lookahead-happo+name"`` -> ``("happo", True, "name")``; ``"mappo"`` -> ``("mappo", False, None)``."""
    base, _, variant = kind.partition("+")
    lookahead = base.startswith("lookahead-")
    return base.removeprefix("lookahead-"), lookahead, variant or None


def sweep_dir(spec: Mapping[str, Any]) -> Path:
    return Path(spec["storage"]).absolute() / spec["name"]


def trials(spec: Mapping[str, Any]) -> list[Trial]:
    """The trials of a checked spec, seed-major (an interrupted sweep holds every group's first seeds)."""
    keys = list(spec["grid"])
    combos = list(itertools.product(*spec["grid"].values())) or [()]
    out = []
    for seed, env, kind, combo in itertools.product(spec["seeds"], spec["envs"], spec["algos"], combos):
        algo, lookahead, variant = parse_kind(kind)
        config = run_config.preset_config(env, algo, spec["preset"]) if spec["preset"] else {}
        config = {**config, **copy.deepcopy(dict(spec["config"]))}
        config.update(
            env=env,
            algo=algo,
            seed=seed,
            steps=spec["steps"],
            eval_every=spec["eval"]["every"],
            eval_episodes=spec["eval"]["episodes"],
            checkpoint_every=spec["checkpoint_every"],
            keep_checkpoints=spec["keep_checkpoints"],
        )
        config.setdefault("threads", max(1, int(spec["resources"]["cpu"])))  # torch threads: the trial's CPUs
        label = ",".join([kind, *(f"{k}={v}" for k, v in zip(keys, combo))])
        try:
            if lookahead:  # with a preset, the lookahead settings of the same regime, written out
                overrides = dict(spec["variants"][variant]) if variant else {}
                if spec["preset"]:
                    config["lookahead"] = run_config.preset_lookahead(env, spec["preset"], **overrides)
                else:
                    config["lookahead"] = overrides or True
            for key, value in zip(keys, combo):
                run_config.apply_set(config, f"{key}={yaml.safe_dump(value, default_flow_style=True).strip()}")
            config = run_config.validate(config)
        except run_config.ConfigError as error:
            raise SweepSpecError(f"sweep spec trial {env} {label} seed {seed}: {error}") from None
        run_dir = sweep_dir(spec) / "runs" / env.replace("/", "_") / label / f"seed-{seed}"
        out.append(Trial(env, label, seed, config, str(run_dir)))
    return out
