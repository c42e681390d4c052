"""HAPPO vs lookahead-HAPPO on MA-MuJoCo HalfCheetah 2x3 at equal real env steps, with a plot.

    python examples/halfcheetah_lookahead.py [--steps 60000] [--out runs/hc_lookahead]

The task's default preset (regime grl2) with smaller rollouts: iterations of about 2000 steps (10 envs x
200 steps by default), cut into the preset's number of minibatches (40 of 50 steps) for the agents and the
critic (runs.resize_rollout). The lookahead arm starts its model-based phase after 4000 warm-up steps. At
this budget both are early in training: the point is the pipeline; see benchmarks/RESULTS.md for longer
runs.
"""

import argparse
from pathlib import Path

from marl_lookahead import runs
from marl_lookahead.plotting import plot_runs

ENV = "mamujoco/HalfCheetah-2x3-v0"

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--n-envs", type=int, default=10)
    parser.add_argument("--out", default="runs/hc_lookahead")
    args = parser.parse_args()
    base = {
        **runs.resize_rollout(runs.preset_config(ENV, "happo"), args.n_envs, 2000 // args.n_envs),
        "env": ENV,
        "steps": args.steps,
        "seed": 0,
        "checkpoint_every": 0,
    }
    arms = {"happo": base, "lookahead-happo": {**base, "lookahead": {"warmup_steps": 4_000}}}
    out = Path(args.out)
    for name, config in arms.items():
        result = runs.train_run(config, out / name / "seed-0", progress_bar=True)
        evaluation = result["evaluation"]
        mean, std = evaluation["mean_return"], evaluation["std_return"]
        print(f"{name}: {result['steps']} steps, return {mean:.1f} +- {std:.1f}")
    print("plot:", plot_runs([out / name for name in arms], out / "curves.png"))
