"""A sweep's summary: the evaluations of its finished trials, their mean and standard error over seeds
per env, group and evaluation (``summary.csv``) and the curves (``curves.png``)."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_lookahead import runs
from marl_lookahead.sweep_spec import Trial

SUMMARY, CURVES = "summary.csv", "curves.png"


def evaluation_rows(todo: Sequence[Trial]) -> list[dict[str, Any]]:
    """The evaluations of the finished trials: one row per trial and evaluation (env, algo = the
    trial's group label, seed, steps, eval_return, eval_success, wall_s)."""
    rows = []
    for trial in todo:
        if runs.finished_result(trial.run_dir) is None:
            continue
        for row in runs.read_evaluations(trial.run_dir):
            rows.append(
                dict(
                    env=trial.env,
                    algo=trial.label,
                    seed=trial.seed,
                    steps=row["steps"],
                    eval_return=row["eval_return"],
                    eval_success=row["eval_success"],
                    wall_s=row["wall_s"],
                )
            )
    return rows


def write_summary(folder: Path, todo: Sequence[Trial]) -> list[dict[str, Any]]:
    """``summary.csv`` and ``curves.png`` of the finished trials (nothing while none has finished)."""
    summary = summarize(evaluation_rows(todo))
    if summary:
        write_csv(folder / SUMMARY, summary)
        plot_curves(summary, folder / CURVES)
    return summary


def summarize(rows: list[dict]) -> list[dict]:
    """Mean and standard error over seeds of each group's k-th evaluation: return (``mean``,
    ``stderr``) and success rate (``success``, ``success_stderr``; NaN for envs without one). A group is
    an ``algo`` (a label), per ``env`` when the rows have one."""
    out = []
    for env, algo in dict.fromkeys((r.get("env"), r["algo"]) for r in rows):
        by_seed: dict[int, list[dict]] = {}
        for r in rows:
            if r["algo"] == algo and r.get("env") == env:
                by_seed.setdefault(r["seed"], []).append(r)
        for k in range(min(len(v) for v in by_seed.values())):
            returns, success = ([float(v[k][key]) for v in by_seed.values()] for key in ("eval_return", "eval_success"))
            out.append(dict(
                **({} if env is None else {"env": env}),
                algo=algo,
                steps=int(np.mean([v[k]["steps"] for v in by_seed.values()])),
                **dict(zip(("mean", "stderr"), mean_and_stderr(returns))),
                **dict(zip(("success", "success_stderr"), mean_and_stderr(success))),
                n_seeds=len(returns),
                wall_s=float(np.mean([float(v[k]["wall_s"]) for v in by_seed.values()])),
            ))  # fmt: skip
    return out


def mean_and_stderr(values: list[float]) -> tuple[float, float]:
    """Mean and standard error over seeds (0 for one seed; NaN for NaN values)."""
    values = np.asarray(values, dtype=float)
    return float(values.mean()), float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0


def plot_curves(summary: list[dict], path: Path, title: str | None = None) -> None:
    """Return curves (and success-rate curves where an env reports success) with one standard error;
    one row of panels per env (``title`` names a single unnamed env)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(dict.fromkeys(r.get("env", title) for r in summary))
    panels = [("mean", "stderr", "evaluation return")]
    if any(not math.isnan(float(r.get("success", math.nan))) for r in summary):
        panels.append(("success", "success_stderr", "evaluation success rate"))
    fig, axes = plt.subplots(len(envs), len(panels), figsize=(6 * len(panels), 4 * len(envs)), squeeze=False)
    for row, env in zip(axes, envs):
        in_env = [r for r in summary if r.get("env", title) == env]
        for ax, (key, err, label) in zip(row, panels):
            for algo in dict.fromkeys(r["algo"] for r in in_env):
                rs = [r for r in in_env if r["algo"] == algo]
                x = np.array([r["steps"] for r in rs])
                m = np.array([float(r.get(key, math.nan)) for r in rs])
                s = np.array([float(r.get(err, math.nan)) for r in rs])
                ax.plot(x, m, label=f"{algo} (n={rs[0]['n_seeds']})")
                ax.fill_between(x, m - s, m + s, alpha=0.25)
            ax.set(xlabel="env steps", ylabel=label, title=env)
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` (dicts with the same keys) as a CSV file, written atomically."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def read_summary(path: str | Path) -> list[dict]:
    """Rows of a ``summary.csv`` with their numeric fields parsed."""
    numbers = ("mean", "stderr", "success", "success_stderr", "wall_s")
    with open(path, newline="") as f:
        return [
            dict(r, steps=int(r["steps"]), n_seeds=int(r["n_seeds"]), **{k: float(r[k]) for k in numbers if k in r})
            for r in csv.DictReader(f)
        ]
