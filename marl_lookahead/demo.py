"""The README's main job (``marl-lookahead demo``, run by ``make demo``).

1. The paper's Figure 3 on TwoVariable: MAPPO vs lookahead-MAPPO over several seeds, with a PNG of the
   learning curves and the optimisation paths over the reward landscape.
2. A short MA-MuJoCo HalfCheetah 2x3 run of HAPPO and of lookahead-HAPPO side by side, one process and
   one torch thread each (the paper preset, which is the task's default regime grl2, with 2000-step
   iterations cut into the preset's number of minibatches), as ordinary run directories
   (``marl-lookahead eval`` / ``plot`` work on them), evaluated every few thousand steps (deterministic
   policies, fresh episodes). The lookahead is the cheap twin-free one (:data:`LOOKAHEAD`: the behaviour is
   the previous policy pi^{k-1}, about HAPPO's cost), which measured best on this task at 1M steps under
   grl2 without normalization; on the normalized preset the suite's seed 0 has it below HAPPO at 1M.
3. The HAPPO policy this project trained for 1M steps on the task's default preset (``--preset paper``:
   grl2 with observation normalization and reward scaling, the normalization folded into the zips' first
   layers; shipped in the package, see :mod:`marl_lookahead.pretrained`), evaluated here, and a GIF of it
   running beside the fresh short run's policy (needs headless GL; without it one line says how to get it
   and the rest still runs).
Writes ``halfcheetah.png`` (the evaluation points of both runs and of the shipped run's training),
``halfcheetah.gif`` and ``summary.csv``, and prints the summary table. See :data:`MINUTES` for how long
it takes.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

HALFCHEETAH = "mamujoco/HalfCheetah-2x3-v0"
SHIPPED = "halfcheetah-2x3-happo"
FRAME = {"width": 320, "height": 240, "camera_name": "track"}  # each GIF panel: pixels, the following camera
FRAME_EVERY = 2  # a GIF frame every 2 env steps: 10 fps is real time for HalfCheetah (dt 0.05 s)
# forecast="last_step" with scale -1: collect with pi^{k-1} and update pi^k from it through the corrected
# update (benchmarks/RESULTS.md, lookahead study: 5193 +- 178 vs HAPPO 4065 +- 240 at 1M steps x 4 seeds,
# grl2 without normalization; the suite on the normalized preset, seed 0: -282 vs HAPPO 7423, see RESULTS.md)
LOOKAHEAD = {"forecast": "last_step", "lookahead_epochs": None, "lookahead_scale": -1.0, "warmup_steps": 4_000}
# wall minutes on an idle 2-core machine (measured: benchmarks/RESULTS.md, "First hour"): full, quick
MINUTES = {"full": 3, "quick": 1}


def run_demo(out: str | Path = "runs/demo", quick: bool = False) -> dict[str, Any]:
    """Run the three parts into ``out``; returns the rows of the summary table."""
    import torch as th

    from marl_lookahead import figure3, pretrained, runs
    from marl_lookahead.algos.rollout import evaluate_policies
    from marl_lookahead.sweep import process_pool
    from marl_lookahead.video import headless_gl_problem

    th.set_num_threads(1)
    out = Path(out)
    seeds, budget = (2, 960) if quick else (4, 1600)
    print(f"[1/3] Figure 3 on {figure3.ENV}: MAPPO vs lookahead-MAPPO, {seeds} seeds x {budget} real samples")
    tic = time.perf_counter()
    fig3 = figure3.compare(seeds=seeds, budget=budget, gap_iterations=8, out=out / "figure3")
    fig3_seconds = time.perf_counter() - tic
    for line in fig3.lines(gap_iterations=8)[:-1]:
        print("   ", line)

    # iterations of 2000 steps; episodes last 1000 steps, so every env finishes a few of them
    steps, n_envs, eval_every, episodes = (8_000, 2, 4_000, 2) if quick else (60_000, 10, 10_000, 5)
    print(
        f"[2/3] {HALFCHEETAH}: HAPPO (the bar) and lookahead-HAPPO (collecting with the previous policy, in a "
        f"second process beside it), {steps} env steps each, evaluated every {eval_every} steps "
        f"({episodes} deterministic episodes)"
    )
    base = {
        **runs.resize_rollout(runs.preset_config(HALFCHEETAH, "happo"), n_envs, 2000 // n_envs),  # grl2: 40 x 50
        "env": HALFCHEETAH,
        "steps": steps,
        "seed": 0,
        "checkpoint_every": 0,
        "eval_every": eval_every,
        "eval_episodes": episodes,
    }
    arms = {"hc-happo": base, "hc-lookahead-happo": {**base, "lookahead": LOOKAHEAD}}
    with process_pool(1, threads=1) as pool:  # one torch thread in each process: the two arms use two cores
        beside = pool.submit(_train_arm, arms["hc-lookahead-happo"], out / "hc-lookahead-happo" / "seed-0", False)
        results = {"hc-happo": _train_arm(base, out / "hc-happo" / "seed-0", True)}
        results["hc-lookahead-happo"] = beside.result()
    rows: list[dict[str, Any]] = [
        _row(f"{name} ({steps // 1000}k steps)", result["evaluation"], seconds)
        for name, (result, seconds) in results.items()
    ]

    models, info = pretrained.load(SHIPPED)
    print(
        f"[3/3] the shipped {info['algo'].upper()} policy ({info['steps']:,} steps, this project's own run: "
        f"{info['trained_with']}): evaluation and a GIF beside the fresh {steps // 1000}k-step HAPPO"
    )
    tic = time.perf_counter()
    shipped = evaluate_policies(models, info["env"], episodes, True, 0, **info["env_kwargs"])
    rows.append(
        _row(
            f"shipped {info['algo'].upper()} ({info['steps'] // 1_000_000}M steps)", shipped, time.perf_counter() - tic
        )
    )
    curves = _plot(
        out / "halfcheetah.png",
        {name: runs.read_evaluations(out / name / "seed-0") for name in arms},
        info,
        rows[-1]["mean_return"],
    )

    problem = headless_gl_problem()
    gif = None
    if problem is None:
        tic = time.perf_counter()
        titles = (f"fresh HAPPO, {steps // 1000}k steps", f"shipped HAPPO, {info['steps'] // 1_000_000}M steps")
        gif = _gif(
            out / "halfcheetah.gif",
            out / "hc-happo" / "seed-0" / runs.FINAL,
            models,
            info,
            titles=titles,
            max_steps=40 if quick else 300,
        )
        gif_seconds = time.perf_counter() - tic
    else:
        print(f"GIF skipped: {problem}")

    ratio, lo, hi, reduction = fig3.ratios["lookahead"]
    print()
    print(f"{'part':<52} {'result':<44} {'wall s':>7}")
    score = f"ratio {ratio:.2f} (95% CI {lo:.2f}-{hi:.2f}), gap -{reduction:.0%}"
    print(f"{'Figure 3: samples to R>=3.8, lookahead/MAPPO':<52} {score:<44} {fig3_seconds:>7.0f}")
    for row in rows:
        score = f"{row['mean_return']:.1f} +- {row['std_return']:.1f} over {row['episodes']} episodes"
        print(f"{row['part'] + ' evaluation return':<52} {score:<44} {row['wall_s']:>7.0f}")
    if gif is not None:
        print(f"{'GIF (fresh | shipped)':<52} {str(gif):<44} {gif_seconds:>7.0f}")
    print(
        f"(HalfCheetah at {steps} steps is the very start of training; {curves} (b) shows where the "
        "shipped run's 1M steps get)"
    )
    print()
    summary = _write_summary(out / "summary.csv", fig3, fig3_seconds, rows)
    print(f"Figure 3 plot: {fig3.png}")
    print(
        f"HalfCheetah evaluations: {curves}; runs: {out / 'hc-happo'}, {out / 'hc-lookahead-happo'}; table: {summary}"
    )
    print(f"video: {gif}" if gif is not None else "video: none (no headless GL; see the line above)")
    print(f"next: marl-lookahead eval {out / 'hc-lookahead-happo' / 'seed-0'} --episodes 5 --video hc.gif")
    return {"figure3": fig3.ratios, "halfcheetah": rows, "gif": None if gif is None else str(gif)}


def _train_arm(config: dict[str, Any], run_dir: Path, progress_bar: bool) -> tuple[dict[str, Any], float]:
    """One HalfCheetah arm in ``run_dir``: ``(runs.train_run's result, wall seconds)``. A run of an earlier
    demo there is moved aside (``overwrite``), so the demo can be run again."""
    from marl_lookahead import runs

    tic = time.perf_counter()
    bar = True if progress_bar else None
    result = runs.train_run(config, run_dir, overwrite=True, progress_bar=bar, echo=print)
    return result, time.perf_counter() - tic


def _row(part: str, evaluation: dict[str, Any], seconds: float) -> dict[str, Any]:
    return {
        "part": part,
        "mean_return": float(evaluation["mean_return"]),
        "std_return": float(evaluation["std_return"]),
        "episodes": len(evaluation["returns"]),
        "wall_s": round(seconds, 1),
    }


def _plot(path: Path, fresh: dict[str, list[dict[str, Any]]], info: dict[str, Any], shipped_return: float) -> Path:
    """Two panels: (a) the fresh runs' evaluation points (mean +- std over episodes); (b) the shipped
    run's curve over its 1M steps (``info["curve"]``), with the fresh runs' last points and the return of
    the shipped policy measured here."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, evaluations in fresh.items():
        x = [r["steps"] for r in evaluations]
        y = [r["eval_return"] for r in evaluations]
        std = [json.loads(r["returns"])["std_return"] for r in evaluations]
        left.errorbar(x, y, yerr=std, marker="o", capsize=3, label=name)
        right.plot(x[-1:], y[-1:], marker="o", linestyle="none", label=f"{name} (this demo)")
    left.set_title("(a) this demo's runs: deterministic evaluations")
    steps, returns = zip(*info["curve"]["points"])
    right.plot(steps, returns, marker=".", color="black", label=f"shipped run: {info['curve']['label']}")
    right.plot(
        [info["steps"]],
        [shipped_return],
        marker="*",
        markersize=12,
        linestyle="none",
        color="tab:red",
        label="shipped policy, evaluated here",
    )
    right.set_title(f"(b) the shipped run, {info['steps']:,} steps (seed {info['seed']})")
    for axes in (left, right):
        axes.set_xlabel("env steps")
        axes.set_ylabel("return (mean over episodes)")
        axes.grid(alpha=0.3)
    left.legend(fontsize=8)
    right.legend(fontsize=8, loc="upper left")
    right.set_ylim(top=max(shipped_return, max(returns)) * 1.45)
    figure.suptitle(f"{HALFCHEETAH}: HAPPO and lookahead-HAPPO")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _gif(
    path: Path, fresh_dir: Path, shipped: dict[str, Any], info: dict[str, Any], titles: tuple[str, str], max_steps: int
) -> Path:
    """The fresh run's final policy and the shipped one, the same seeded episode side by side."""
    from marl_lookahead.algos.agent_record import load_agents
    from marl_lookahead.video import play, side_by_side, write_video

    classes = json.loads((fresh_dir / "trainer.json").read_text()).get("agent_classes", {})
    fresh = load_agents(fresh_dir, list(shipped), classes)  # from agents.json and the zips' tensors: no pickle
    panels = []
    for title, models in zip(titles, (fresh, shipped)):
        frames, total, played, fps = play(
            models, info["env"], seed=0, max_steps=max_steps, frame_every=FRAME_EVERY, **FRAME, **info["env_kwargs"]
        )
        panels.append((f"{title}: return {round(total)} in {played} steps", frames))
    return write_video(path, side_by_side(panels), fps / FRAME_EVERY)


def _write_summary(path: Path, fig3: Any, fig3_seconds: float, rows: list[dict[str, Any]]) -> Path:
    ratio, lo, hi, reduction = fig3.ratios["lookahead"]
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["part", "result", "mean_return", "std_return", "episodes", "wall_s"])
        writer.writerow(
            [
                "Figure 3: samples to R>=3.8, lookahead/MAPPO",
                f"ratio {ratio:.3f} (95% CI {lo:.3f}-{hi:.3f}), gap -{reduction:.1%}",
                "",
                "",
                "",
                round(fig3_seconds, 1),
            ]
        )
        for row in rows:
            writer.writerow(
                [
                    row["part"],
                    "evaluation return",
                    f"{row['mean_return']:.2f}",
                    f"{row['std_return']:.2f}",
                    row["episodes"],
                    row["wall_s"],
                ]
            )
    return path
