"""The MA-MuJoCo suite (the paper's Table 1): six tasks x six arms, on the machinery of ``lookahead_study.py``.

    nohup .venv/bin/python benchmarks/suite.py > benchmarks/out/suite.log 2>&1 &     # 1M steps x 3 seeds
    .venv/bin/python benchmarks/suite.py --tasks Walker2d-2x3 --arms happo,lookahead --seeds 1
    .venv/bin/python benchmarks/suite.py --summarize-only     # rewrite the CSVs, figure and table, train nothing

Tasks (``TASKS``): HalfCheetah 2x3 and 3x2, Ant 2x4 and 4x2, Walker2d 2x3, Hopper 3x1. Arms (``ARMS``), each
task under its default preset regime (``presets(env)``): HAPPO, MAPPO, the default lookahead-HAPPO (the
twin), the twin-free control mu = pi^{k-1} (``forecast="last_step"``, scale -1), the random-direction
control (``forecast="random_direction"``: mu = pi^k plus a random step of the last real step's norm) and
the reference row: SB3 PPO on the full single-agent v5 robot with ``VecNormalize`` (observations and
rewards, clip 10), with the task preset's PPO settings (learning rate, n_envs x n_steps, minibatch,
epochs, clip, entropy, gradient clip, gamma, lambda, network) and its own value head.

Runs are seed-major (every task's and arm's seed 0 first), two at a time, each on the code of one git
commit (``--commit``, a ``git archive`` snapshot) and resumable like the study's: a multi-agent run
checkpoints (``Trainer.save``) at every evaluation and resumes exactly; the SB3 reference saves its zip
and its ``VecNormalize`` statistics (npz) and resumes from them with fresh episodes (not bit for bit).
Each finished run writes ``result.json``; a restart skips those.

After every finished run it rewrites, from every finished run under ``--out`` (rows of runs that are
not there, e.g. another machine's, are kept from the existing files):

- ``benchmarks/results/suite.csv``: ``env,arm,steps,seeds,final_mean,final_se,auc_mean,auc_se,
  time_per_step_ratio,commit`` (final = last deterministic evaluation, AUC = mean over evaluations,
  mean and SE over seeds; wall time per step relative to HAPPO over the seeds both finished);
- ``benchmarks/results/suite-seeds.csv``: per seed, final, AUC, wall time per step, kl_gain and its
  floor (lookahead arms), the mean over iterations and agents of ``actions/<agent>/mean_out_of_bounds``;
- ``benchmarks/results/suite-curves.csv`` (every evaluation) and ``suite.png`` (a panel per task);
- ``benchmarks/results/suite_table.md``: the Table 1 form, tasks as columns, arms as rows, final return
  ``mean (SE)``, the best per task in bold, the average rank over tasks (then the same for AUC).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lookahead_study as study  # noqa: E402
from learning import mean_and_stderr  # noqa: E402

TASKS = {  # suite name: (multi-agent env, the full single-agent robot of the reference row)
    "HalfCheetah-2x3": ("mamujoco/HalfCheetah-2x3-v0", "HalfCheetah-v5"),
    "HalfCheetah-3x2": ("mamujoco/HalfCheetah-3x2-v0", "HalfCheetah-v5"),
    "Ant-2x4": ("mamujoco/Ant-2x4-v0", "Ant-v5"),
    "Ant-4x2": ("mamujoco/Ant-4x2-v0", "Ant-v5"),
    "Walker2d-2x3": ("mamujoco/Walker2d-2x3-v0", "Walker2d-v5"),
    "Hopper-3x1": ("mamujoco/Hopper-3x1-v0", "Hopper-v5"),
}
TWIN_FREE = {"lookahead_epochs": None}  # the task's regime may set the twin pass's epochs; these run none
# the twin arm whatever a task's ``lookahead=True`` default is (some tasks default to the twin-free variant):
# grl2's twin pass (400 x 10 model rollouts, 5 lookahead epochs, 40 fit steps per refit), scale 1, as the suite
# measured it on every task (HalfCheetah 2x3's lookahead=True has a cheaper pass since)
TWIN = {"forecast": "learned", "lookahead_scale": 1.0, "lookahead_epochs": 5, "model_rollouts": 400, "fit_steps": 40}
ARMS: dict[str, dict] = {
    "happo": {"lookahead": False, "regime": "default", "config": {}},
    "mappo": {"lookahead": False, "regime": "default", "config": {}, "algo": "mappo"},
    "lookahead": {"lookahead": True, "regime": "default", "config": TWIN},
    "previous": {"lookahead": True, "regime": "default", "config": {
        "forecast": "last_step", "lookahead_scale": -1.0, **TWIN_FREE,
    }},
    "random-direction": {"lookahead": True, "regime": "default", "config": {
        "forecast": "random_direction", **TWIN_FREE,
    }},
    "sb3-ppo": {"lookahead": False, "regime": "default", "config": {}, "reference": "SB3 PPO + VecNormalize"},
}  # fmt: skip
SUITE_COLUMNS = (
    "env", "arm", "steps", "seeds", "final_mean", "final_se", "auc_mean", "auc_se", "time_per_step_ratio", "commit",
)  # fmt: skip
SEED_COLUMNS = (
    "env", "arm", "steps", "seed", "final", "auc", "wall_s_per_step", "kl_gain", "kl_gain_floor",
    "mean_out_of_bounds", "commit",
)  # fmt: skip
PPO_SETTINGS = (  # the preset's agent settings the reference row takes (its value head shares the network shape)
    "learning_rate", "n_steps", "batch_size", "n_epochs", "clip_range", "ent_coef", "max_grad_norm", "gamma",
    "gae_lambda", "policy_kwargs",
)  # fmt: skip
TABLE_METRICS = {"final": "final return", "auc": "AUC (mean over evaluations)"}
ZOO_PPO = {"HalfCheetah": 5819.0, "Hopper": 2410.0, "Walker2d": 3479.0}  # rl-baselines3-zoo PPO at 1M (v3 robots)
COST_TARGETS = {"lookahead": 2.0, "previous": 1.1}  # most wall time per real step, as a multiple of HAPPO's


def reference_arm(arm: dict) -> str:
    """Every arm's wall time per step is measured against HAPPO's."""
    return "happo"


def task_of(env: str) -> str:
    """The suite name of a multi-agent env id."""
    return next(name for name, (ma_env, _) in TASKS.items() if ma_env == env)


# ---------------------------------------------------------------------------------------- the reference row
def run_reference(
    arm_name: str, arm: dict, env: str, seed: int, steps: int, eval_every: int, eval_episodes: int,
    diagnostic_every: int, out: str, commit: str, code: str,
) -> tuple[str, int, str]:  # fmt: skip
    """Train (or resume) SB3 PPO on the single-agent robot of ``env``'s task with VecNormalize and the task
    preset's PPO settings; the same files and evaluation protocol as :func:`lookahead_study.run_one`."""
    study.use_code(Path(code))
    import gymnasium as gym
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from marl_lookahead.algos import presets

    th.set_num_threads(1)
    robot = TASKS[task_of(env)][1]
    cfg = presets(env, "happo")
    ppo = {k: v for k, v in cfg["ppo"].items() if k in PPO_SETTINGS}
    folder = study.run_dir(Path(out), env, steps, arm_name, seed)
    folder.mkdir(parents=True, exist_ok=True)
    progress_file, model_file, stats_file = folder / "progress.json", folder / "model.zip", folder / "vecnormalize.npz"
    venv = VecNormalize(
        make_vec_env(robot, n_envs=cfg["trainer"]["n_envs"], seed=seed), gamma=ppo["gamma"], clip_obs=10.0
    )
    resumed = progress_file.is_file() and model_file.is_file() and stats_file.is_file()
    if resumed:
        progress = json.loads(progress_file.read_text())
        set_normalization(venv, np.load(stats_file))
        model = PPO.load(model_file, env=venv, device="cpu")
        progress["commits"] += [] if commit in progress["commits"] else [commit]
    else:
        model = PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **ppo)
        progress = dict(arm=arm_name, arm_spec=arm, env=env, seed=seed, commits=[commit], curve=[], iterations=[])
    iteration = cfg["trainer"]["n_envs"] * ppo["n_steps"]
    eval_every = iteration * math.ceil(eval_every / iteration)

    def evaluate(wall: float) -> None:
        returns = []
        for k in range(eval_episodes):  # deterministic, on raw rewards, observations by the frozen statistics
            env_k = gym.make(robot)
            obs, _ = env_k.reset(seed=10_000 + seed + k)
            total, done = 0.0, False
            while not done:
                action, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
                obs, reward, terminated, truncated, _ = env_k.step(action)
                total, done = total + float(reward), terminated or truncated
            env_k.close()
            returns.append(total)
        point = dict(steps=int(model.num_timesteps), eval_return=float(np.mean(returns)), wall_s=round(wall, 3))
        progress["curve"].append(point)
        print(f"{arm_name} seed {seed}: {point['steps']} steps, return {point['eval_return']:.1f}", flush=True)

    try:
        if not progress["curve"]:
            evaluate(0.0)
        while model.num_timesteps < steps:
            tic = time.perf_counter()
            model.learn(eval_every, reset_num_timesteps=False)
            evaluate(progress["curve"][-1]["wall_s"] + time.perf_counter() - tic)
            model.save(model_file)
            np.savez(stats_file, **normalization_state(venv))
            study.atomic_write(progress_file, json.dumps(progress))
    finally:
        venv.close()
    study.atomic_write(folder / "result.json", json.dumps(progress))
    for path in (model_file, stats_file):
        path.unlink(missing_ok=True)
    return arm_name, seed, f"finished ({'resumed' if resumed else 'fresh'})"


def normalization_state(venv) -> dict[str, np.ndarray]:
    """VecNormalize's running statistics as arrays (no pickle)."""
    obs, ret = venv.obs_rms, venv.ret_rms
    return dict(obs_mean=obs.mean, obs_var=obs.var, obs_count=np.array(obs.count), ret_mean=np.array(ret.mean),
                ret_var=np.array(ret.var), ret_count=np.array(ret.count))  # fmt: skip


def set_normalization(venv, state) -> None:
    venv.obs_rms.mean, venv.obs_rms.var, venv.obs_rms.count = (
        state["obs_mean"],
        state["obs_var"],
        float(state["obs_count"]),
    )
    venv.ret_rms.mean, venv.ret_rms.var, venv.ret_rms.count = (
        float(state["ret_mean"]), float(state["ret_var"]), float(state["ret_count"])
    )  # fmt: skip


# ---------------------------------------------------------------------------------------- summaries
def seed_rows(runs: list[dict]) -> list[dict]:
    """One row of ``SEED_COLUMNS`` per finished run."""
    rows = []
    for r in runs:
        curve, its = r["curve"], r["iterations"]
        bounds = [
            v for it in its for k, v in it.items() if k.startswith("actions/") and k.endswith("/mean_out_of_bounds")
        ]
        row = dict(env=r["env"], arm=r["arm"], steps=r["budget"], seed=r["seed"], final=curve[-1]["eval_return"])
        row.update(
            auc=float(np.mean([c["eval_return"] for c in curve])),
            wall_s_per_step=curve[-1]["wall_s"] / curve[-1]["steps"],
        )
        for key in ("kl_gain", "kl_gain_floor"):
            values = [it[key] for it in its if key in it]
            row[key] = float(np.mean(values)) if values else math.nan
        row["mean_out_of_bounds"] = float(np.mean(bounds)) if bounds else math.nan
        row["commit"] = "+".join(c[:12] for c in r["commits"])
        rows.append(row)
    return rows


def suite_rows(seeds: list[dict], arms: dict[str, dict] = ARMS) -> list[dict]:
    """One row of ``SUITE_COLUMNS`` per env, budget and arm, from :func:`seed_rows` rows."""
    groups: dict[tuple, list[dict]] = {}
    for r in seeds:
        groups.setdefault((r["env"], r["steps"], r["arm"]), []).append(r)
    rows = []
    for (env, steps, arm), runs in groups.items():
        row = dict(env=env, arm=arm, steps=steps, seeds=len(runs))
        row.update(zip(("final_mean", "final_se"), mean_and_stderr([r["final"] for r in runs])))
        row.update(zip(("auc_mean", "auc_se"), mean_and_stderr([r["auc"] for r in runs])))
        reference = {
            r["seed"]: r["wall_s_per_step"] for r in groups.get((env, steps, reference_arm(arms.get(arm))), [])
        }
        both = [r for r in runs if r["seed"] in reference]
        row["time_per_step_ratio"] = (
            float(np.mean([r["wall_s_per_step"] for r in both]) / np.mean([reference[r["seed"]] for r in both]))
            if both else math.nan
        )  # fmt: skip
        row["commit"] = "+".join(sorted({c for r in runs for c in str(r["commit"]).split("+")}))
        rows.append(row)
    return rows


def table(rows: list[dict], metric: str = "final", arms_order: dict[str, dict] = ARMS) -> str:
    """The Table 1 form of ``rows`` (``SUITE_COLUMNS``, one budget): a column per task (``TASKS`` order, those
    present), a row per arm (``ARMS`` order, then others), ``mean (SE)`` of ``<metric>_mean``, the best mean of
    each task in bold (SE n/a: one seed or NaN), and each arm's average rank over the tasks it has (1 = best; ties
    share the mean rank)."""
    envs = [env for env, _ in TASKS.values() if any(r["env"] == env for r in rows)]
    envs += sorted({r["env"] for r in rows} - set(envs))
    order = {name: i for i, name in enumerate(arms_order)}
    arms = sorted({r["arm"] for r in rows}, key=lambda a: (order.get(a, len(order)), a))
    cell = {(r["env"], r["arm"]): r for r in rows}
    ranks: dict[str, list[float]] = {arm: [] for arm in arms}
    best = {}
    for env in envs:
        present = [(cell[(env, a)][f"{metric}_mean"], a) for a in arms if (env, a) in cell]
        present = [(m, a) for m, a in present if not math.isnan(m)]
        best[env] = max(m for m, _ in present) if present else math.nan
        for mean, arm in present:
            above = sum(m > mean for m, _ in present)
            ties = sum(m == mean for m, _ in present)
            ranks[arm].append(above + (ties + 1) / 2)
    header = "| arm | " + " | ".join(name_of(env) for env in envs) + " | average rank |"
    lines = [header, "|---" * (len(envs) + 2) + "|"]
    for arm in arms:
        cells = []
        for env in envs:
            r = cell.get((env, arm))
            if r is None or math.isnan(r[f"{metric}_mean"]):
                cells.append("-")
                continue
            se = r[f"{metric}_se"]
            one_seed = math.isnan(se) or r.get("seeds", 2) < 2
            text = f"{r[f'{metric}_mean']:.0f} ({'n/a' if one_seed else f'{se:.0f}'})"
            cells.append(f"**{text}**" if r[f"{metric}_mean"] == best[env] else text)
        rank = f"{np.mean(ranks[arm]):.2f}" if ranks[arm] else "-"
        lines.append(f"| {arm} | " + " | ".join(cells) + f" | {rank} |")
    return "\n".join(lines)


def gap_in_se(arm: dict, base: dict) -> tuple[float, float]:
    """``(difference, in_se)``: ``arm``'s final mean minus ``base``'s and that difference in combined SEs
    ``sqrt(se_a^2 + se_b^2)``; with a one-seed cell (no SE) ``in_se`` is +-inf, the difference's sign."""
    difference = arm["final_mean"] - base["final_mean"]
    se = math.hypot(arm["final_se"], base["final_se"])
    one_seed = min(arm["seeds"], base["seeds"]) < 2 or math.isnan(se) or se == 0
    return difference, math.copysign(math.inf, difference) if one_seed else difference / se


def gap_text(difference: float, in_se: float) -> str:
    return f"{difference:+.0f} ({'n/a' if math.isinf(in_se) else f'{in_se:+.1f}'})"


def default_variant(env: str) -> str:
    """The suite arm that ``lookahead=True`` means on ``env`` in this checkout's presets: ``"previous"`` where
    the task's preset sets the twin-free variant (``forecast="last_step"``), else ``"lookahead"`` (the twin)."""
    from marl_lookahead.algos import presets

    return "previous" if presets(env, "happo")["lookahead"].get("forecast") == "last_step" else "lookahead"


def targets(rows: list[dict]) -> str:
    """The issue's targets on ``rows`` (``SUITE_COLUMNS``, one budget), a line per task and a summary:
    HAPPO against the SB3 reference row and the zoo's PPO (``ZOO_PPO``, within 15%); the twin's and the
    twin-free control's final return minus HAPPO's (:func:`gap_in_se`), the better of the two, and the task's
    default (:func:`default_variant`), on which the lookahead targets are counted; the lookahead arms' wall
    time per step against ``COST_TARGETS``."""
    cell = {(r["env"], r["arm"]): r for r in rows}
    variants = {"lookahead": "twin", "previous": "twin-free"}
    lines = [
        "| task | HAPPO / SB3 reference (final; AUC) | HAPPO / zoo PPO | twin - HAPPO (SEs) | twin-free - HAPPO "
        "(SEs) | better variant | default | cost: twin, twin-free |",
        "|---|---|---|---|---|---|---|---|",
    ]
    above = not_below = compared = 0
    for name, (env, _) in TASKS.items():
        happo = cell.get((env, "happo"))
        if happo is None:
            continue
        reference, zoo = cell.get((env, "sb3-ppo")), ZOO_PPO.get(name.split("-")[0])
        versus_reference = "-"
        if reference is not None:
            ratio = happo["final_mean"] / reference["final_mean"]
            auc = happo["auc_mean"] / reference["auc_mean"]
            versus_reference = f"{ratio:.2f}" + (" (met)" if ratio >= 1 else "") + f"; AUC {auc:.2f}"
        versus_zoo = (
            f"{happo['final_mean'] / zoo:.2f}" + (" (met)" if happo["final_mean"] >= 0.85 * zoo else "") if zoo else "-"
        )
        gaps = {arm: gap_in_se(cell[(env, arm)], happo) for arm in variants if (env, arm) in cell}
        default = default_variant(env)
        if default in gaps:
            compared += 1
            above += gaps[default][1] >= 1
            not_below += gaps[default][1] >= -1
        shown = [gap_text(*gaps[arm]) if arm in gaps else "-" for arm in variants]
        better = max(gaps, key=lambda arm: gaps[arm][0]) if gaps else None
        variant = "-" if better is None else variants[better]
        if better is not None and gaps[better][1] < 1:
            variant += " (not above HAPPO)" if gaps[better][0] <= 0 else " (above, within 1 SE)"
        costs = []
        for arm, most in COST_TARGETS.items():
            ratio = cell.get((env, arm), {}).get("time_per_step_ratio", math.nan)
            costs.append("-" if math.isnan(ratio) else f"{ratio:.2f}x" + (" (met)" if ratio <= most else ""))
        lines.append(
            f"| {name} | {versus_reference} | {versus_zoo} | {' | '.join(shown)} | {variant} | {variants[default]} "
            f"| {', '.join(costs)} |"
        )
    lines.append(
        f"\nThe default lookahead (each task's `lookahead=True`, the column `default`) is at least HAPPO - 1 "
        f"combined SE on {not_below} of {compared} tasks (target: all six) and at least HAPPO + 1 SE on {above} "
        f"(target: four or more); with one seed a cell counts by its sign. Cost targets: twin <= "
        f"{COST_TARGETS['lookahead']}x, twin-free <= {COST_TARGETS['previous']}x HAPPO."
    )
    return "\n".join(lines)


def name_of(env: str) -> str:
    return next((name for name, (ma_env, _) in TASKS.items() if ma_env == env), env)


def table_file(
    rows: list[dict],
    arms: dict[str, dict] = ARMS,
    title: str = "MA-MuJoCo suite",
    prefix: str = "suite",
    with_targets: bool = False,
) -> str:
    """``<prefix>_table.md``: per budget, the final-return and the AUC table, with how many seeds each cell has
    (and, ``with_targets``, the :func:`targets` section)."""
    parts = []
    for steps in sorted({r["steps"] for r in rows}):
        budget = [r for r in rows if r["steps"] == steps]
        seeds = sorted({r["seeds"] for r in budget})
        parts.append(
            f"{title}, {steps} steps, {'/'.join(map(str, seeds))} seeds per cell, mean (SE) over seeds; "
            f"generated by `benchmarks/{prefix}.py` from `{prefix}.csv`."
        )
        for metric, name in TABLE_METRICS.items():
            parts += [f"\n{name}:\n", table(budget, metric, arms)]
        if with_targets:
            parts += ["\ntargets:\n", targets(budget)]
    return "\n".join(parts) + "\n"


def write_outputs(
    out: Path,
    results: Path,
    prefix: str = "suite",
    arms: dict[str, dict] = ARMS,
    title: str = "MA-MuJoCo suite",
    with_targets: bool = False,
) -> list[dict]:
    """Rewrite ``<prefix>.csv``, ``<prefix>-seeds.csv``, ``<prefix>-curves.csv``, ``<prefix>.png`` and
    ``<prefix>_table.md`` under ``results`` from every finished run under ``out`` (keeping other runs' rows
    of the existing files); returns the ``<prefix>.csv`` rows."""
    runs = study.finished_runs(out)
    seeds_file, suite_file, curves_file = (
        results / f"{prefix}-seeds.csv",
        results / f"{prefix}.csv",
        results / f"{prefix}-curves.csv",
    )
    fresh = seed_rows(runs)
    seeds = study.kept_rows(seeds_file, {(r["env"], r["steps"], r["arm"], r["seed"]) for r in fresh},
                            ("env", "steps", "arm", "seed")) + fresh  # fmt: skip
    if not seeds:
        return []
    results.mkdir(parents=True, exist_ok=True)
    study.replace_csv(seeds_file, [{k: r[k] for k in SEED_COLUMNS} for r in seeds])
    rows = suite_rows(seeds, arms)
    study.replace_csv(suite_file, [{k: r[k] for k in SUITE_COLUMNS} for r in rows])
    curves = [dict(study.run_key(r), commit=r["commits"][-1][:12], **c) for r in runs for c in r["curve"]]
    curves = study.kept_rows(curves_file, {tuple(study.run_key(r).values()) for r in runs},
                             ("env", "budget", "arm", "seed")) + curves  # fmt: skip
    study.replace_csv(curves_file, curves)
    study.plot(
        curves, results / f"{prefix}.png", columns=3, plain=lambda arm: not arms.get(arm, {}).get("lookahead", True)
    )
    (results / f"{prefix}_table.md").write_text(table_file(rows, arms, title, prefix, with_targets))
    return rows


README_BEGIN = "<!-- suite table: generated by benchmarks/suite.py from benchmarks/results/suite.csv -->"
README_END = "<!-- end of suite table -->"


def readme_block(rows: list[dict]) -> str:
    """The README's copy of the suite (between ``README_BEGIN`` and ``README_END``): the largest budget's
    final-return table of ``rows`` (``SUITE_COLUMNS``) with a line saying how many seeds its cells have."""
    steps = max(r["steps"] for r in rows)
    budget = [r for r in rows if r["steps"] == steps]
    seeds = "/".join(map(str, sorted({r["seeds"] for r in budget})))
    caption = (
        f"Final deterministic return at {steps:,} steps, mean (SE) over {seeds} seeds per cell (n/a: one seed); "
        "best per task in bold; [suite.csv](benchmarks/results/suite.csv) has the AUC and the cost."
    )
    return "\n".join([README_BEGIN, caption, "", table(budget, "final"), README_END])


def update_readme(readme: Path, rows: list[dict]) -> None:
    """Replace the block between ``README_BEGIN`` and ``README_END`` of ``readme`` with ``readme_block(rows)``."""
    text = readme.read_text()
    start, end = text.find(README_BEGIN), text.find(README_END)
    if start < 0 or end < start:
        raise ValueError(f"{readme} has no suite block: it needs the lines {README_BEGIN!r} and {README_END!r}")
    readme.write_text(text[:start] + readme_block(rows) + text[end + len(README_END) :])


def summarize(out: Path, results: Path, readme: Path | None) -> None:
    """``write_outputs`` for the suite, then the README's table from the rewritten ``suite.csv`` (unless
    ``readme`` is None)."""
    write_outputs(out, results, with_targets=True)
    if readme is not None and (results / "suite.csv").is_file():
        update_readme(readme, read_rows(results / "suite.csv"))


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: study.parse_number(v) for k, v in r.items()} for r in csv.DictReader(f)]


def run_pool(jobs: list[tuple], workers: int, after_each: Callable[[], object]) -> None:
    """Run ``jobs`` (``(function, arm name, arm, env, seed, ...)``) ``workers`` at a time, each in a fresh
    spawned process; ``after_each()`` after every finished or failed run (a failed run stays unfinished and
    a restart resumes it)."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=context, max_tasks_per_child=1) as pool:
        futures = {pool.submit(*job): job for job in jobs}
        for future in as_completed(futures):
            job = futures[future]
            label = f"{name_of(job[3])} {job[1]} seed {job[4]}"
            try:
                print(f"{label}: {future.result()[2]}", flush=True)
            except Exception:
                print(f"{label}: FAILED\n{traceback.format_exc()}", flush=True)
            after_each()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=",".join(TASKS), help=f"comma-separated, from {list(TASKS)}")
    parser.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated, from {list(ARMS)}")
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1")
    parser.add_argument("--eval-every", type=int, default=None, help="default: steps / 20")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--diagnostic-every", type=int, default=4, help="iterations between noise floors")
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (one core each)")
    parser.add_argument("--commit", default="HEAD", help="git commit whose marl_lookahead the runs use")
    parser.add_argument("--out", default="benchmarks/out/suite")
    parser.add_argument("--results", default="benchmarks/results")
    parser.add_argument("--summarize-only", action="store_true", help="rewrite the outputs, print the table")
    parser.add_argument(
        "--readme",
        default=str(Path(__file__).resolve().parents[1] / "README.md"),
        help="README whose suite block gets the final-return table; 'none' leaves it alone",
    )
    args = parser.parse_args()
    tasks, arms = args.tasks.split(","), args.arms.split(",")
    for flag, names, known in (("--tasks", tasks, TASKS), ("--arms", arms, ARMS)):
        unknown = [n for n in names if n not in known]
        if unknown:
            parser.error(f"{flag} {unknown} are not known; use names from {list(known)}")
    out, results = Path(args.out), Path(args.results)
    args.readme = None if args.readme == "none" else Path(args.readme)
    if args.summarize_only:
        summarize(out, results, args.readme)
        print((results / "suite_table.md").read_text() if (results / "suite_table.md").is_file() else "no runs")
        return
    commit, code = study.export_code(args.commit, out)
    print(f"code: {commit} ({code})", flush=True)
    eval_every = args.eval_every or max(1, args.steps // 20)
    jobs = []
    for seed in range(args.seeds):
        for task in tasks:
            env = TASKS[task][0]
            for name in arms:
                if (study.run_dir(out, env, args.steps, name, seed) / "result.json").is_file():
                    continue
                run = run_reference if "reference" in ARMS[name] else study.run_one
                jobs.append((run, name, ARMS[name], env, seed, args.steps, eval_every, args.eval_episodes,
                             args.diagnostic_every, str(out), commit, str(code)))  # fmt: skip
    print(f"{len(jobs)} runs to do: " + ", ".join(f"{name_of(j[3])}/{j[1]}/{j[4]}" for j in jobs), flush=True)
    run_pool(jobs, args.workers, lambda: summarize(out, results, args.readme))
    summarize(out, results, args.readme)
    print((results / "suite_table.md").read_text() if (results / "suite_table.md").is_file() else "no runs", flush=True)


if __name__ == "__main__":
    main()
