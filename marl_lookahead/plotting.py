"""Learning curves of run directories: mean and standard error over seeds, one line per run group.

The curves are SB3's ``rollout/ep_rew_mean``: the mean return of the latest training episodes (actions
sampled from the policies), not the deterministic evaluations of ``evaluations.csv`` or ``eval``.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

X_COLUMNS = {"steps": "time/total_timesteps", "time": "time/time_elapsed"}
Y_COLUMN = "rollout/ep_rew_mean"


def seed_dirs(run: str | Path) -> list[Path]:
    """The seed directories of a run group (``runs/NAME`` holding ``seed-*/``), or the run itself."""
    run = Path(run)
    if (run / "progress.csv").is_file():
        return [run]
    found = sorted(p for p in run.glob("seed-*") if (p / "progress.csv").is_file())
    if not found:
        raise ValueError(f"{run} has no progress.csv and no seed-*/progress.csv; is it a run directory?")
    return found


def read_curve(progress_csv: Path, x: str = "steps") -> tuple[np.ndarray, np.ndarray]:
    """``(x, mean episode return)`` rows of one SB3 ``progress.csv`` that have a return."""
    if x not in X_COLUMNS:
        raise ValueError(f"x must be one of {sorted(X_COLUMNS)}, got {x!r}")
    xs, ys = [], []
    with progress_csv.open(newline="") as handle:
        for row in csv.DictReader(handle):
            if row.get(Y_COLUMN) and row.get(X_COLUMNS[x]):
                xs.append(float(row[X_COLUMNS[x]]))
                ys.append(float(row[Y_COLUMN]))
    return np.asarray(xs), np.asarray(ys)


def group_curve(run: str | Path, x: str = "steps", points: int = 100) -> dict[str, np.ndarray]:
    """Seeds of one run group interpolated onto a common grid (up to the shortest seed).

    :return: ``{"x", "mean", "sem", "n_seeds"}``; ``sem`` is the standard error over seeds (0 for one).
    """
    curves = [read_curve(d / "progress.csv", x) for d in seed_dirs(run)]
    curves = [c for c in curves if len(c[0])]
    if not curves:
        raise ValueError(f"{run}: no logged episode returns yet")
    end = min(c[0][-1] for c in curves)
    start = max(c[0][0] for c in curves)
    grid = np.linspace(start, end, points) if end > start else np.array([end])
    values = np.stack([np.interp(grid, cx, cy) for cx, cy in curves])
    sem = values.std(axis=0, ddof=1) / np.sqrt(len(values)) if len(values) > 1 else np.zeros(len(grid))
    return {"x": grid, "mean": values.mean(axis=0), "sem": sem, "n_seeds": np.array(len(values))}


def curve_label(run: str | Path, n_seeds: int) -> str:
    """``"NAME (3 seeds)"`` / ``"NAME (1 seed)"``."""
    return f"{Path(run).name} ({n_seeds} seed{'' if n_seeds == 1 else 's'})"


def plot_title(runs: Sequence[str | Path]) -> str:
    """The envs of the runs (from their ``config.yaml``) and what the curves show."""
    envs = sorted({env for run in runs for folder in seed_dirs(run) if (env := _config_env(folder))})
    shown = "SB3 rollout/ep_rew_mean: training episodes' mean return (not the deterministic `eval`), +- SE over seeds"
    return f"{', '.join(envs)}\n{shown}" if envs else shown


def _config_env(folder: Path) -> str | None:
    import yaml

    try:
        config = yaml.safe_load((folder / "config.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return None
    return config.get("env") if isinstance(config, dict) else None


def plot_runs(runs: Sequence[str | Path], out: str | Path, x: str = "steps") -> Path:
    """Draw each run group's mean return +- standard error into ``out`` (PNG) and write
    ``out`` with suffix ``.csv``: one row per group with its final mean, sem and seed count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure, axes = plt.subplots(figsize=(7, 4.5))
    rows = []
    for run in runs:
        curve = group_curve(run, x)
        label = curve_label(run, int(curve["n_seeds"]))
        axes.plot(curve["x"], curve["mean"], label=label)
        axes.fill_between(curve["x"], curve["mean"] - curve["sem"], curve["mean"] + curve["sem"], alpha=0.25)
        rows.append([str(run), int(curve["n_seeds"]), curve["x"][-1], curve["mean"][-1], curve["sem"][-1]])
    axes.set_xlabel("env steps" if x == "steps" else "wall time (s)")
    axes.set_ylabel("return of training episodes (mean, sampled actions)")
    axes.set_title(plot_title(runs), fontsize=10)
    axes.grid(alpha=0.3)
    axes.legend()
    figure.tight_layout()
    figure.savefig(out, dpi=120)
    plt.close(figure)
    with out.with_suffix(".csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["run", "n_seeds", f"final_{x}", "final_mean_return", "final_sem"])
        writer.writerows(rows)
    return out
