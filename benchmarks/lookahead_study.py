"""The lookahead study (issue 14): HAPPO against lookahead-HAPPO with each lever of LookaheadConfig.

    nohup .venv/bin/python benchmarks/lookahead_study.py > benchmarks/out/lookahead-study.log 2>&1 &
    .venv/bin/python benchmarks/lookahead_study.py --arms happo,lookahead,scale-auto --seeds 3
    .venv/bin/python benchmarks/lookahead_study.py --summarize-only      # rewrite the tables, train nothing

One command runs the whole screen (default: every arm of ``ARMS`` on ``mamujoco/HalfCheetah-2x3-v0``,
300k steps x 3 seeds, seed-major so that all arms' seed 0 finish first, two runs at a time). It is
resumable: each run checkpoints (``Trainer.save``) at every evaluation into
``<out>/runs/<steps>/<arm>/seed<k>/`` and writes ``result.json`` when it finishes; a restarted study
skips finished runs and resumes unfinished ones from their last checkpoint. Arms whose levers the
code does not have yet are skipped with a message, so a restart picks them up once they exist.

Every run uses the code of one git commit (``--commit``, default HEAD), exported with ``git archive``
into ``<out>/code/<commit>/`` and put first on the worker's ``sys.path``: uncommitted edits in the
working tree never leak into a run, and each run records its commit(s).

An arm is ``{"lookahead": bool, "regime": preset regime ("default": the task's own, "harl", "grl2"), "config":
LookaheadConfig overrides}``,
optionally with ``"algo"`` (default ``"happo"``), ``"ppo"`` (agent_models overrides) and ``"trainer"`` (Trainer
overrides, e.g. ``mean_bound_coef``);
``--extra-arms`` JSON adds arms (e.g. the best combination). Every run, plain HAPPO included, runs the
noise-floor diagnostics every ``--diagnostic-every`` iterations (plain HAPPO: ``lookahead_steps=0``,
which trains exactly as plain HAPPO and only adds the diagnostics).

After every finished run it rewrites ``benchmarks/results/lookahead-study.csv`` (one row per arm and
budget: final deterministic return, mean over evaluations = AUC, mean kl_gain and its floor, mean
step_cosine and its floor, training wall time per real step relative to the plain arm of the same
regime, over the seeds both finished), ``benchmarks/results/lookahead-study-curves.csv`` (every
evaluation of every run), ``benchmarks/results/lookahead-study.png`` and
``<out>/iterations.csv`` (every iteration's ``lookahead/`` logs).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning import mean_and_stderr, write_csv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PLAIN = {"lookahead_steps": 0}
REGIMES = ("default", "grl2", "harl")  # an arm's "regime": the task's own preset regime, or a named one
NORM_OBS = {"normalize_observations": True}
NORM_BOTH = {"normalize_observations": True, "normalize_reward": True}
ARMS: dict[str, dict] = {
    "happo": {"lookahead": False, "regime": "harl", "config": {}},
    "lookahead": {"lookahead": True, "regime": "harl", "config": {}},
    "alpha-0.25": {"lookahead": True, "regime": "harl", "config": {"lookahead_scale": 0.25}},
    "alpha-0.5": {"lookahead": True, "regime": "harl", "config": {"lookahead_scale": 0.5}},
    "ensemble-4": {"lookahead": True, "regime": "harl", "config": {"lookahead_ensemble": 4}},
    "rollouts-10x": {"lookahead": True, "regime": "harl", "config": {"lookahead_rollouts": 10.0}},
    "shared-order": {
        "lookahead": True, "regime": "harl", "config": {"shared_order": True, "first_agent": "start"}
    },
    "critic-copy": {"lookahead": True, "regime": "harl", "config": {"lookahead_critic": "copy"}},
    "epochs-3": {"lookahead": True, "regime": "harl", "config": {"lookahead_epochs": 3}},
    "scale-auto": {"lookahead": True, "regime": "harl", "config": {"lookahead_scale": "auto"}},
    "happo-grl2": {"lookahead": False, "regime": "grl2", "config": {}},
    # the authors' 800 x 10 twin steps (grl2's own 400 x 10 since the study chose it as the default)
    "lookahead-grl2": {"lookahead": True, "regime": "grl2", "config": {"model_rollouts": 800}},
    # the combination chosen before the screen's results (the levers the audit's diagnostics argue for):
    "combo": {"lookahead": True, "regime": "harl", "config": {
        "shared_order": True, "first_agent": "start", "lookahead_scale": "auto", "lookahead_critic": "copy",
    }},
    # chosen after the first seed-0 diagnostics (K = 4 doubled step_cosine over its floor; the shared
    # order made kl_gain positive):
    "combo-ensemble": {"lookahead": True, "regime": "harl", "config": {
        "lookahead_ensemble": 4, "shared_order": True, "first_agent": "start", "lookahead_scale": "auto",
    }},
    # K = 4 within the 2x budget: each member a third of the epochs (combo-ensemble cost 3.1x in-run)
    "ensemble-4-e5-auto": {"lookahead": True, "regime": "harl", "config": {
        "lookahead_ensemble": 4, "lookahead_epochs": 5, "lookahead_scale": "auto",
    }},
    # the authors' MA-MuJoCo setting (xlnwel/grl2-jax) beyond the regime: one HAPPO order per iteration with
    # the first agent at pi^k, and a lookahead copy of the critic (on grl2's own 400 x 10 twin steps)
    "grl2-authors": {"lookahead": True, "regime": "grl2", "config": {
        "shared_order": True, "first_agent": "start", "lookahead_critic": "copy",
    }},
    # grl2 within the 2x cost bound: 400 x 10 twin steps (as many rows as the real batch) instead of 800 x 10,
    # so the lookahead psi pass costs what the real one does (lookahead-grl2 ran at 2.5x in-run)
    "lookahead-grl2-400": {"lookahead": True, "regime": "grl2", "config": {"model_rollouts": 400}},
    # the same without the observation normalization and reward scaling that HalfCheetah 2x3's grl2 preset
    # gained later: a code with normalization, run against a code from before it, with the same settings
    "lookahead-grl2-400-raw": {
        "lookahead": True, "regime": "grl2", "config": {"model_rollouts": 400},
        "trainer": {"normalize_observations": False, "normalize_reward": False},
    },
    # grl2-authors within the 2x bound: the critic copy fine-tunes for one epoch instead of the critic's 5
    "grl2-authors-critic-1": {"lookahead": True, "regime": "grl2", "config": {
        "shared_order": True, "first_agent": "start", "lookahead_critic": "copy", "lookahead_critic_epochs": 1,
    }},
    # the control of the default (lookahead-grl2-400): mu = pi^k - (pi~ - pi^k), a step of pi~'s size the
    # other way. Where pi~ forecasts nothing (step_cosine ~0), this separates "a perturbed behaviour and
    # the off-policy correction" from "a forecast of the teammates": if it does as well, the gain is the former
    "grl2-reflected": {"lookahead": True, "regime": "grl2", "config": {"model_rollouts": 400, "lookahead_scale": -1.0}},
    # the default with the twin refitted every other iteration (issue 17 item 4: half the refit's cost)
    "lookahead-grl2-400-fit2": {"lookahead": True, "regime": "grl2", "config": {"model_rollouts": 400, "fit_every": 2}},
    # the twin-free control (seventh session): mu = pi^k + (pi^k - pi^{k-1}), the last real step repeated, no
    # twin and no second psi pass (~1x cost). If the gain is "a behaviour one step away + the corrected
    # update", this keeps it without the twin; its step_cosine is the real steps' own autocorrelation
    "grl2-last-step": {"lookahead": True, "regime": "grl2", "config": {
        "forecast": "last_step", "lookahead_epochs": None,
    }},
    # the same with alpha = -1: mu = pi^{k-1}, the previous policy (a lagged behaviour, also twin-free)
    "grl2-previous": {"lookahead": True, "regime": "grl2", "config": {
        "forecast": "last_step", "lookahead_epochs": None, "lookahead_scale": -1.0,
    }},
    # plain HAPPO with a smaller step (actors' clip 0.2 -> 0.1): does a more conservative on-policy update give
    # what the off-policy corrected update from a perturbed behaviour gives?
    "happo-grl2-clip-0.1": {"lookahead": False, "regime": "grl2", "config": {}, "ppo": {"clip_range": 0.1}},
    # actions that stay in the box (Walker2d 2x3 where the means drifted to 10-19 outside):
    # the actor-loss penalty on out-of-bound means (coefficient 1), pi~'s trust region (the lookahead epochs
    # stop early past an estimated KL(pi^k || pi~) of 1.5 x 0.05 on a minibatch), and both
    "happo-grl2-bound": {"lookahead": False, "regime": "grl2", "config": {}, "trainer": {"mean_bound_coef": 1.0}},
    "lookahead-grl2-400-bound": {
        "lookahead": True, "regime": "grl2", "config": {"model_rollouts": 400}, "trainer": {"mean_bound_coef": 1.0},
    },
    "lookahead-grl2-400-tr": {
        "lookahead": True, "regime": "grl2", "config": {"model_rollouts": 400, "lookahead_target_kl": 0.05},
    },
    "lookahead-grl2-400-bound-tr": {
        "lookahead": True, "regime": "grl2", "config": {"model_rollouts": 400, "lookahead_target_kl": 0.05},
        "trainer": {"mean_bound_coef": 1.0},
    },
    # the random-direction control: mu = pi^k + a step of the last real step's norm in a random direction of
    # each agent's actor parameters (no twin): "any perturbation" against "the previous policy" and "pi~"
    "grl2-random-direction": {"lookahead": True, "regime": "grl2", "config": {
        "forecast": "random_direction", "lookahead_epochs": None,
    }},
    # running observation / state normalization (VecNormalize-style), and with return-based reward scaling
    "happo-norm-obs": {"lookahead": False, "regime": "harl", "config": {}, "trainer": NORM_OBS},
    "happo-norm-obs-reward": {"lookahead": False, "regime": "harl", "config": {}, "trainer": NORM_BOTH},
    "happo-grl2-norm-obs": {"lookahead": False, "regime": "grl2", "config": {}, "trainer": NORM_OBS},
    "happo-grl2-norm-obs-reward": {"lookahead": False, "regime": "grl2", "config": {}, "trainer": NORM_BOTH},
}  # fmt: skip
COLUMNS = (
    "env", "arm", "steps", "seeds", "final_mean", "final_se", "auc_mean", "auc_se", "kl_gain",
    "kl_gain_floor", "step_cosine", "step_cosine_floor", "time_per_step_ratio",
)  # fmt: skip
DIAGNOSTICS = (
    "kl_gain", "kl_gain_lookahead", "kl_gain_floor", "step_cosine", "step_cosine_floor", "scale", "scale_star",
)  # fmt: skip


# ---------------------------------------------------------------------------------------- code snapshot
def export_code(commit: str, out: Path) -> tuple[str, Path]:
    """``git archive`` of ``commit``'s ``marl_lookahead`` package into ``out/code/<full hash>/``."""
    full = subprocess.check_output(["git", "rev-parse", commit], cwd=ROOT, text=True).strip()
    target = out / "code" / full
    if not (target / "marl_lookahead" / "__init__.py").is_file():
        staging = out / "code" / f".{full}.tmp"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        archive = subprocess.check_output(["git", "archive", full, "marl_lookahead"], cwd=ROOT)
        subprocess.run(["tar", "-x", "-C", str(staging)], input=archive, check=True)
        shutil.rmtree(target, ignore_errors=True)
        staging.rename(target)
    return full, target


def use_code(code: Path) -> None:
    """Put a code snapshot first on ``sys.path`` (before any ``marl_lookahead`` import)."""
    if str(code) not in sys.path:
        sys.path.insert(0, str(code))
    import marl_lookahead

    if Path(marl_lookahead.__file__).resolve().parent != (code / "marl_lookahead").resolve():
        raise RuntimeError(f"marl_lookahead was imported from {marl_lookahead.__file__}, not from {code}")


def missing_fields(arm: dict, code: Path) -> list[str]:
    """The arm's LookaheadConfig fields (and preset regime) this code snapshot lacks, checked in a
    subprocess so the study's own process imports no snapshot."""
    probe = (
        "import dataclasses, json, sys; sys.path.insert(0, sys.argv[1]);"
        "from marl_lookahead.algos import LookaheadConfig, presets;"
        "import importlib, importlib.util as util; grouped = 'marl_lookahead.algos.lookahead_config';"
        "names = set(importlib.import_module(grouped).KEYS) if util.find_spec(grouped) else "
        "{f.name for f in dataclasses.fields(LookaheadConfig)};"
        "arm = json.loads(sys.argv[2]); miss = [k for k in arm['config'] if k not in names];"
        "miss += [] if arm['regime'] in (None, 'harl') or 'regime' in presets.__code__.co_varnames else ['regime'];"
        "miss += [] if 'diagnostic_every' in names else ['diagnostic_every'];"
        "import inspect; from marl_lookahead.algos import Trainer;"
        "miss += [k for k in arm.get('trainer', {}) if k not in inspect.signature(Trainer).parameters];"
        "print(json.dumps(miss))"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe, str(code), json.dumps(arm)], capture_output=True, text=True, check=True
    )
    return json.loads(result.stdout)


# ---------------------------------------------------------------------------------------- one run
def run_dir(out: Path, env: str, steps: int, arm: str, seed: int) -> Path:
    """``<out>/runs/<env with / as _>/<budget>/<arm>/seed<k>``."""
    return out / "runs" / env.replace("/", "_") / str(steps) / arm / f"seed{seed}"


def build_trainer(arm: dict, env: str, seed: int, diagnostic_every: int):
    """A fresh Trainer for ``arm``: the env's preset (with the arm's regime) and its LookaheadConfig."""
    import importlib

    from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models, presets

    regime = None if arm["regime"] == "default" else regime_of(arm)  # "default": the task's own regime
    if regime == "harl" and not hasattr(importlib.import_module("marl_lookahead.algos.presets"), "preset_regimes"):
        regime = None  # a snapshot before 932d710: HARL's values were every task's own preset, unnamed
    cfg = presets(env, arm.get("algo", "happo"), regime=regime)
    cfg["ppo"].update(arm.get("ppo", {}))  # an arm may also override the agents' PPO settings
    for key, value in arm.get("trainer", {}).items():  # and the Trainer's (critic_kwargs key by key)
        cfg["trainer"][key] = {**cfg["trainer"].get(key, {}), **value} if isinstance(value, dict) else value
    lookahead = {**cfg["lookahead"], **arm["config"], "diagnostic_every": diagnostic_every}
    if not arm["lookahead"]:
        lookahead.update(PLAIN)
    # flat keys: LookaheadConfig.from_dict on code with the config's groups, the constructor before them
    build_config = getattr(LookaheadConfig, "from_dict", None) or (lambda flat: LookaheadConfig(**flat))
    return Trainer(
        env,
        agent_models(env, seed=seed, **cfg["ppo"]),
        seed=seed,
        verbose=0,
        lookahead=build_config(lookahead),
        **cfg["trainer"],
    )


def iteration_logs(trainer) -> dict[str, float]:
    """This iteration's ``lookahead/`` values (per-agent ones as ``<agent>/<key>``)."""
    return {k: float(v) for k, v in trainer.lookahead_logs.items()}


def run_one(
    arm_name: str, arm: dict, env: str, seed: int, steps: int, eval_every: int, eval_episodes: int,
    diagnostic_every: int, out: str, commit: str, code: str,
) -> tuple[str, int, str]:  # fmt: skip
    """Train (or resume) one run; returns ``(arm, seed, status message)``. Writes ``result.json``."""
    use_code(Path(code))
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from marl_lookahead.algos import Trainer

    th.set_num_threads(1)
    folder = run_dir(Path(out), env, steps, arm_name, seed)
    folder.mkdir(parents=True, exist_ok=True)
    progress_file, checkpoint = folder / "progress.json", folder / "checkpoint"
    trainer = None
    if progress_file.is_file() and checkpoint.is_dir():
        progress = json.loads(progress_file.read_text())
        trainer = Trainer.load(checkpoint, verbose=0)
        if trainer.num_timesteps == progress["curve"][-1]["steps"]:
            progress["commits"] += [] if commit in progress["commits"] else [commit]
            resumed = f"resumed at {trainer.num_timesteps} steps"
        else:  # killed between the checkpoint and the progress file: start over
            trainer.close()
            trainer = None
    if trainer is None:
        trainer = build_trainer(arm, env, seed, diagnostic_every)
        progress = dict(arm=arm_name, arm_spec=arm, env=env, seed=seed, commits=[commit])
        progress.update(curve=[], iterations=[])
        resumed = "fresh"
    trainer.nan_checkpoint = str(folder / "nan_checkpoint")  # a NaN stop keeps its last good state here

    class Recorder(BaseCallback):
        def _on_step(self) -> bool:
            times = {f"time_{k}": v for k, v in trainer.times.items()}
            logs = iteration_logs(trainer)
            actions = {f"actions/{k}": v for k, v in getattr(trainer.last_iteration, "actions", {}).items()}
            progress["iterations"].append({"steps": trainer.num_timesteps, **logs, **actions, **times})
            return True

    iteration = trainer.n_envs * trainer.n_steps
    eval_every = iteration * math.ceil(eval_every / iteration)

    def evaluate(wall: float) -> None:
        result = trainer.evaluate(eval_episodes, seed=10_000 + seed)
        point = dict(steps=trainer.num_timesteps, eval_return=result["mean_return"], wall_s=round(wall, 3))
        progress["curve"].append(point)
        message = f"{arm_name} seed {seed}: {point['steps']} steps, return {point['eval_return']:.1f}"
        print(message, flush=True)

    try:
        if not progress["curve"]:
            evaluate(0.0)
        while trainer.num_timesteps < steps:
            tic = time.perf_counter()
            trainer.learn(eval_every, callback=Recorder())
            evaluate(progress["curve"][-1]["wall_s"] + time.perf_counter() - tic)  # training time only
            trainer.save(checkpoint)  # then the progress file: both at the same step count
            atomic_write(progress_file, json.dumps(progress))
    finally:
        trainer.close()
    atomic_write(folder / "result.json", json.dumps(progress))
    shutil.rmtree(checkpoint, ignore_errors=True)
    return arm_name, seed, f"finished ({resumed})"


def atomic_write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------- summaries
def finished_runs(out: Path) -> list[dict]:
    """Every finished run under ``out``, with its ``budget`` (the steps it was run for)."""
    paths = sorted((out / "runs").glob("*/*/*/seed*/result.json"))
    return [{**json.loads(p.read_text()), "budget": int(p.parts[-4])} for p in paths]


def plain_arm(arm: dict) -> str | None:
    """The arm whose wall time per step is the reference: plain HAPPO of the same regime."""
    matches = [n for n, a in ARMS.items() if not a["lookahead"] and regime_of(a) == regime_of(arm)]
    return matches[0] if matches else None


def regime_of(arm: dict) -> str:
    """The arm's preset regime; ``None`` (recorded by runs before the regimes were named, all of which
    trained HARL's values) is ``"harl"``."""
    return arm["regime"] or "harl"


def groups(runs: list[dict]) -> dict[tuple[str, int], list[dict]]:
    """The runs by ``(env, budget)``."""
    out: dict[tuple[str, int], list[dict]] = {}
    for r in runs:
        out.setdefault((r["env"], r["budget"]), []).append(r)
    return out


def summarize(runs: list[dict], reference: Callable[[dict], str | None] = plain_arm) -> list[dict]:
    """One row of ``COLUMNS`` per env, budget and arm (``reference``: see :func:`summarize_group`)."""
    return [
        row for (env, steps), group in groups(runs).items() for row in summarize_group(group, env, steps, reference)
    ]


def summarize_group(
    runs: list[dict], env: str, steps: int, reference: Callable[[dict], str | None] = plain_arm
) -> list[dict]:
    """One row of ``COLUMNS`` per arm of the runs of one env and budget; ``reference(arm spec)`` names the
    arm whose wall time per step is the unit of ``time_per_step_ratio`` (default: :func:`plain_arm`)."""
    by_arm: dict[str, dict[int, dict]] = {}
    for r in runs:
        by_arm.setdefault(r["arm"], {})[r["seed"]] = r
    per_step = {arm: {s: r["curve"][-1]["wall_s"] / r["curve"][-1]["steps"] for s, r in seeds.items()}
                for arm, seeds in by_arm.items()}  # fmt: skip
    rows = []
    for arm, seeds in by_arm.items():
        finals = [r["curve"][-1]["eval_return"] for r in seeds.values()]
        aucs = [np.mean([c["eval_return"] for c in r["curve"]]) for r in seeds.values()]
        row = dict(env=env, arm=arm, steps=steps, seeds=len(seeds))
        row.update(zip(("final_mean", "final_se"), mean_and_stderr(finals)))
        row.update(zip(("auc_mean", "auc_se"), mean_and_stderr(aucs)))
        for key in ("kl_gain", "kl_gain_floor", "step_cosine", "step_cosine_floor"):
            values = [value_of(it, key, r["arm_spec"]) for r in seeds.values() for it in r["iterations"] if key in it]
            row[key] = float(np.mean(values)) if values else math.nan
        ref = reference(next(iter(seeds.values()))["arm_spec"])
        both = sorted(set(seeds) & set(per_step.get(ref, {})))
        row["time_per_step_ratio"] = (
            float(np.mean([per_step[arm][s] for s in both]) / np.mean([per_step[ref][s] for s in both]))
            if both else math.nan
        )  # fmt: skip
        rows.append(row)
    return rows


def value_of(iteration: dict, key: str, arm: dict) -> float:
    """``iteration[key]``, but ``kl_gain`` of a ``first_agent="start"`` run recorded before commit
    88f54cd is recomputed: there the first agent's mu was the model the real update then changed in
    place, so its KL(new || mu) is exactly 0 and its gain read KL(new || start) instead of 0; the
    per-agent logs give the right mean (NaN for runs that kept none)."""
    if key != "kl_gain" or arm["config"].get("first_agent") != "start":
        return iteration[key]
    agents = [k.removesuffix("/kl_gain") for k in iteration if k.endswith("/kl_gain")]
    if not agents:
        return math.nan
    gains = [0.0 if iteration[f"{a}/kl_new_lookahead"] == 0.0 else iteration[f"{a}/kl_gain"] for a in agents]
    return float(np.mean(gains))


def write_outputs(out: Path, results: Path) -> list[dict]:
    """Rewrite the study's files from every finished run under ``out``; returns the CSV rows. Rows and
    curves of runs that are not under ``out`` (an earlier machine's, whose run folders are gone) are kept
    from the existing files, so a study continued elsewhere adds to them."""
    runs = finished_runs(out)
    if not runs:
        return []
    rows = summarize(runs)
    table, curves_file = results / "lookahead-study.csv", results / "lookahead-study-curves.csv"
    rows = kept_rows(table, {(r["env"], r["steps"], r["arm"]) for r in rows}, ("env", "steps", "arm")) + rows
    results.mkdir(parents=True, exist_ok=True)
    replace_csv(table, [{k: r[k] for k in COLUMNS} for r in rows])
    curves = [dict(run_key(r), commit=r["commits"][-1][:12], **c) for r in runs for c in r["curve"]]
    fresh = {tuple(run_key(r).values()) for r in runs}
    curves = kept_rows(curves_file, fresh, ("env", "budget", "arm", "seed")) + curves
    replace_csv(curves_file, curves)
    keys = ("steps", "active", *DIAGNOSTICS)
    iterations = [dict(run_key(r), **{k: it.get(k, "") for k in keys}) for r in runs for it in r["iterations"]]
    if iterations:
        write_csv(out / "iterations.csv", iterations)
    plot(curves, results / "lookahead-study.png")
    return rows


def replace_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` to ``path`` atomically (two studies may share the results folder)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write_csv(tmp, rows)
    os.replace(tmp, path)


def kept_rows(path: Path, fresh: set[tuple], key: tuple[str, ...]) -> list[dict]:
    """The rows of the CSV file ``path`` (numbers parsed) whose ``key`` columns are not in ``fresh``."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = [{k: parse_number(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return [r for r in rows if tuple(r[k] for k in key) not in fresh]


def parse_number(text: str) -> int | float | str:
    """``text`` as an int, else a float (``nan`` included), else unchanged."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def run_key(run: dict) -> dict:
    return dict(env=run["env"], budget=run["budget"], arm=run["arm"], seed=run["seed"])


def markdown(rows: list[dict], runs: list[dict]) -> str:
    """The study table for RESULTS.md, with each arm's median measured alpha* (``scale_star``), its mean
    ``kl_gain_lookahead`` (pi~'s own gain over every agent, the one comparable with the floor; n/a for
    runs from before it was logged) and the
    in-run overhead: the median over lookahead iterations of the iteration's wall time (diagnostics left
    out) over its real rollout and real update, the part a plain iteration also has (side by side
    within each iteration, so robust to the machine's load; the median drops the first, full model fit)."""
    stars: dict[tuple, list[float]] = {}
    own_gain: dict[tuple, list[float]] = {}
    overhead: dict[tuple, list[float]] = {}
    for r in runs:
        key = (r["env"], r["budget"], r["arm"])
        active = [it for it in r["iterations"] if it.get("active") == 1.0]
        stars.setdefault(key, []).extend(
            it["scale_star"] for it in active if not math.isnan(it.get("scale_star", math.nan))
        )
        own_gain.setdefault(key, []).extend(it["kl_gain_lookahead"] for it in active if "kl_gain_lookahead" in it)
        overhead.setdefault(key, []).extend(
            sum(v for k, v in it.items() if k.startswith("time_") and k != "time_diagnostics")
            / (it["time_real_rollout"] + it["time_real_update"])
            for it in active
        )

    def num(x: float, digits: int = 0) -> str:
        return "n/a" if math.isnan(x) else f"{x:.{digits}f}"

    def times(x: float) -> str:
        return "n/a" if math.isnan(x) else f"{x:.2f}x"

    def sci(x: float) -> str:
        return "n/a" if math.isnan(x) else f"{x:+.2e}"

    lines = [
        "| env | steps | arm | seeds | final return | AUC | kl_gain | kl_gain of pi~ | kl_gain_floor | step_cosine "
        "| step_cosine_floor | alpha* (median) | time/step vs plain | in-run overhead |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = {name: i for i, name in enumerate(ARMS)}
    for r in sorted(rows, key=lambda r: (r["env"], r["steps"], order.get(r["arm"], len(order)))):
        key = (r["env"], r["steps"], r["arm"])
        star = float(np.median(stars[key])) if stars.get(key) else math.nan
        own = float(np.mean(own_gain[key])) if own_gain.get(key) else math.nan
        lines.append(
            f"| {r['env'].split('/')[-1]} | {r['steps']} | {r['arm']} | {r['seeds']} | "
            f"{num(r['final_mean'])} +- {num(r['final_se'])} | "
            f"{num(r['auc_mean'])} +- {num(r['auc_se'])} | {sci(r['kl_gain'])} | {sci(own)} | "
            f"{sci(r['kl_gain_floor'])} | "
            f"{num(r['step_cosine'], 3)} | {num(r['step_cosine_floor'], 3)} | {num(star, 2)} | "
            f"{times(r['time_per_step_ratio'])} | "
            f"{times(float(np.median(overhead[key])) if overhead.get(key) else math.nan)} |"
        )
    return "\n".join(lines)


def bounds_markdown(runs: list[dict], tail: float = 0.25) -> str:
    """Per run, how far the agents' Gaussian means lie outside the action box (the ``actions/`` logs,
    averaged over agents): over the whole run, over its last ``tail`` of iterations and the worst iteration;
    the same for pi~ and pi~'s own step ``lookahead/<agent>/lookahead_kl`` (KL(pi^k || pi~) on the twin
    batch) where the run has them. Runs from before the ``actions/`` logs are left out."""

    def per_iteration(it: dict, suffix: str) -> float:
        values = [v for k, v in it.items() if k.endswith(suffix) and k.startswith(("actions/", "agent"))]
        return float(np.mean(values)) if values else math.nan

    def stats(values: list[float]) -> str:
        values = [v for v in values if not math.isnan(v)]
        if not values:
            return "n/a"
        last = values[-max(1, int(len(values) * tail)) :]
        return f"{np.mean(values):.2f} / {np.mean(last):.2f} / {max(values):.2f}"

    lines = [
        "| env | steps | arm | seed | final return | mean outside (run / last quarter / worst) | fraction of states "
        "| pi~'s mean outside | pi~'s KL to pi^k (twin batch) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    order = {name: i for i, name in enumerate(ARMS)}
    for r in sorted(runs, key=lambda r: (r["env"], r["budget"], order.get(r["arm"], len(order)), r["seed"])):
        its = r["iterations"]
        if not any(k.startswith("actions/") for it in its for k in it):
            continue
        lines.append(
            f"| {r['env'].split('/')[-1]} | {r['budget']} | {r['arm']} | {r['seed']} "
            f"| {r['curve'][-1]['eval_return']:.0f} "
            f"| {stats([per_iteration(it, '/mean_out_of_bounds') for it in its])} "
            f"| {stats([per_iteration(it, '/mean_out_of_bounds_fraction') for it in its])} "
            f"| {stats([per_iteration(it, '/lookahead_mean_out_of_bounds') for it in its])} "
            f"| {stats([per_iteration(it, '/lookahead_kl') for it in its])} |"
        )
    return "\n".join(lines)


def plot(
    curves: list[dict], path: Path, columns: int | None = None, plain: Callable[[str], bool] | None = None
) -> None:
    """Per env and budget a panel (``columns`` per row, default: all in one row) of the mean evaluation
    curve of each arm over its seeds (rows of the curves CSV), one standard error shaded; arms for which
    ``plain(arm)`` holds are dashed (default: the plain arms of ``ARMS``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: dict[tuple, dict[str, dict[int, list[dict]]]] = {}
    for c in curves:
        panels.setdefault((c["env"], c["budget"]), {}).setdefault(c["arm"], {}).setdefault(c["seed"], []).append(c)
    columns = columns or len(panels)
    rows = math.ceil(len(panels) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(9 * columns, 5.5 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    plain = plain or (lambda arm: ARMS.get(arm, {}).get("lookahead") is False)
    palette = plt.get_cmap("tab20").colors
    palette = palette[::2] + palette[1::2]  # ten distinct hues first, then their light shades
    color = {arm: palette[i % 20] for i, arm in enumerate(sorted({c["arm"] for c in curves}))}  # same in every panel
    for ax, ((env, steps), arms) in zip(axes.flat, sorted(panels.items())):
        for arm, seeds in arms.items():
            runs = [sorted(points, key=lambda c: c["steps"]) for points in seeds.values()]
            n = min(len(r) for r in runs)
            x = np.array([runs[0][k]["steps"] for k in range(n)])
            y = np.array([[r[k]["eval_return"] for r in runs] for k in range(n)])
            mean = y.mean(1)
            se = y.std(1, ddof=1) / np.sqrt(y.shape[1]) if y.shape[1] > 1 else np.zeros(n)
            style = "--" if plain(arm) else "-"
            ax.plot(x, mean, style, color=color[arm], label=f"{arm} (n={len(runs)})")
            ax.fill_between(x, mean - se, mean + se, color=color[arm], alpha=0.15)
        ax.set(xlabel="env steps", ylabel="deterministic evaluation return", title=f"{env}, {steps} steps")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="mamujoco/HalfCheetah-2x3-v0")
    parser.add_argument("--arms", default=None, help=f"comma-separated (default: all), from {list(ARMS)}")
    parser.add_argument(
        "--extra-arms", type=json.loads, default={},
        help='JSON {"name": {"lookahead": true, "regime": "default", "config": {...}, "ppo": {...}}}, added to the '
        'arms; "regime" is "default" (the task\'s own preset regime), "grl2" or "harl"',
    )  # fmt: skip
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seeds", type=int, default=3, help="seeds first-seed .. N-1")
    parser.add_argument(
        "--first-seed", type=int, default=0,
        help="skip the seeds below this (more seeds for arms whose first runs live elsewhere: use another --out)",
    )  # fmt: skip
    parser.add_argument("--eval-every", type=int, default=None, help="default: steps / 20")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--diagnostic-every", type=int, default=4, help="iterations between noise floors")
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (one core each)")
    parser.add_argument("--commit", default="HEAD", help="git commit whose marl_lookahead the runs use")
    parser.add_argument("--out", default="benchmarks/out/lookahead-study")
    parser.add_argument("--results", default="benchmarks/results")
    parser.add_argument("--summarize-only", action="store_true", help="rewrite the tables, print markdown")
    args = parser.parse_args()
    for name, arm in args.extra_arms.items():
        if not isinstance(arm, dict) or arm.get("regime") not in REGIMES:
            regime = arm.get("regime") if isinstance(arm, dict) else arm
            parser.error(f"--extra-arms {name!r}: regime={regime!r} is not allowed; use one of {list(REGIMES)}")
    ARMS.update(args.extra_arms)
    names = args.arms.split(",") if args.arms else list(ARMS)
    unknown = [n for n in names if n not in ARMS]
    if unknown:
        parser.error(f"--arms {unknown} are not arms; use {list(ARMS)} or define them with --extra-arms")
    out, results = Path(args.out), Path(args.results)
    if args.summarize_only:
        print(markdown(write_outputs(out, results), finished_runs(out)))
        print("\n" + bounds_markdown(finished_runs(out)))
        return
    commit, code = export_code(args.commit, out)
    print(f"code: {commit} ({code})", flush=True)
    available = []
    for name in names:
        missing = missing_fields(ARMS[name], code)
        if missing:
            print(f"arm {name}: skipped, commit {commit[:12]} lacks {missing}", flush=True)
        else:
            available.append(name)
    eval_every = args.eval_every or max(1, args.steps // 20)
    jobs = [
        (name, ARMS[name], args.env, seed, args.steps, eval_every, args.eval_episodes, args.diagnostic_every,
         str(out), commit, str(code))
        for seed in range(args.first_seed, args.seeds) for name in available
        if not (run_dir(out, args.env, args.steps, name, seed) / "result.json").is_file()
    ]  # fmt: skip
    print(f"{len(jobs)} runs to do: " + ", ".join(f"{j[0]}/{j[3]}" for j in jobs), flush=True)
    import multiprocessing

    context = multiprocessing.get_context("spawn")  # a fresh interpreter per run, importing the snapshot
    with ProcessPoolExecutor(args.workers, mp_context=context, max_tasks_per_child=1) as pool:
        futures = {pool.submit(run_one, *job): job for job in jobs}
        for future in as_completed(futures):
            name, seed = futures[future][0], futures[future][3]
            try:
                print(f"{name} seed {seed}: {future.result()[2]}", flush=True)
            except Exception:  # the run stays unfinished; a restart resumes it
                print(f"{name} seed {seed}: FAILED\n{traceback.format_exc()}", flush=True)
            write_outputs(out, results)
    print(markdown(write_outputs(out, results), finished_runs(out)), flush=True)


if __name__ == "__main__":
    main()
