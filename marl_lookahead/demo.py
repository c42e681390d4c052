"""The README's main job (``marl-lookahead demo``, run by ``make demo``).

1. The paper's Figure 3 on TwoVariable: MAPPO vs lookahead-MAPPO over several seeds, with a PNG of the
   learning curves and the optimisation paths over the reward landscape.
2. A short MA-MuJoCo HalfCheetah 2x3 run of HAPPO and of lookahead-HAPPO (HARL's preset, smaller rollouts),
   as ordinary run directories (``marl-lookahead eval`` / ``plot`` work on them), and their curves.
Prints a summary table and where the PNGs and runs are. About 3 minutes on 2 CPU cores; ``quick`` is
about one minute.
"""

from __future__ import annotations

import time
from pathlib import Path

HALFCHEETAH = "mamujoco/HalfCheetah-2x3-v0"


def run_demo(out: str | Path = "runs/demo", quick: bool = False) -> dict:
    """Run both parts into ``out``; returns the numbers of the summary table."""
    import torch as th

    from marl_lookahead import figure3, runs
    from marl_lookahead.plotting import plot_runs

    th.set_num_threads(1)
    out = Path(out)
    seeds, budget = (2, 960) if quick else (4, 1600)
    print(f"[1/2] Figure 3 on {figure3.ENV}: MAPPO vs lookahead-MAPPO, {seeds} seeds x {budget} real samples")
    tic = time.perf_counter()
    fig3 = figure3.compare(seeds=seeds, budget=budget, gap_iterations=8, out=out / "figure3")
    fig3_seconds = time.perf_counter() - tic
    for line in fig3.lines(gap_iterations=8)[:-1]:
        print("   ", line)

    # iterations of 2000 steps; episodes last 1000 steps, so every env finishes a few of them
    steps, n_envs = (8_000, 2) if quick else (60_000, 10)
    print(f"[2/2] {HALFCHEETAH}: HAPPO vs lookahead-HAPPO, {steps} env steps each")
    base = {**runs.preset_config(HALFCHEETAH, "happo"), "env": HALFCHEETAH, "steps": steps, "seed": 0,
            "n_envs": n_envs, "checkpoint_every": 0}
    base["ppo"]["n_steps"] = 2000 // n_envs
    base["ppo"]["batch_size"] = 2000
    base["critic_kwargs"]["batch_size"] = 2000
    arms = {"hc-happo": base, "hc-lookahead-happo": {**base, "lookahead": {"warmup_steps": 4_000}}}
    results = {}
    for name, config in arms.items():
        tic = time.perf_counter()
        result = runs.train_run(config, out / name / "seed-0", progress_bar=True, echo=print)
        results[name] = {**result["evaluation"], "seconds": time.perf_counter() - tic}
    curves = plot_runs([out / name for name in arms], out / "halfcheetah.png")

    ratio, lo, hi, reduction = fig3.ratios["lookahead"]
    print()
    print(f"{'part':<46} {'result':<44} {'wall s':>7}")
    score = f"ratio {ratio:.2f} (95% CI {lo:.2f}-{hi:.2f}), gap -{reduction:.0%}"
    print(f"{'Figure 3: samples to R>=3.8, lookahead/MAPPO':<46} {score:<44} {fig3_seconds:>7.0f}")
    for name, r in results.items():
        score = f"{r['mean_return']:.1f} +- {r['std_return']:.1f} over {len(r['returns'])} episodes"
        print(f"{name + ' evaluation return':<46} {score:<44} {r['seconds']:>7.0f}")
    print(f"(HalfCheetah at {steps} steps is the very start of training, before returns take off around "
          "150k steps; benchmarks/RESULTS.md has 1M-step curves)")
    print()
    print(f"Figure 3 plot: {fig3.png}")
    print(f"HalfCheetah curves: {curves}; runs: {out / 'hc-happo'}, {out / 'hc-lookahead-happo'}")
    print(f"next: marl-lookahead eval {out / 'hc-lookahead-happo' / 'seed-0'} --episodes 5 --video hc.mp4")
    return {"figure3": fig3.ratios, "halfcheetah": results}
