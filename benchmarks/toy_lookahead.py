"""The paper's Figure 3: MAPPO vs lookahead-MAPPO on TwoVariable (see ``marl_lookahead.figure3``).

    python benchmarks/toy_lookahead.py --seeds 20 --oracle

The last line is machine-readable: ``ratio=<x> ci=<lo>,<hi> gap_reduction=<y> seeds=<n>``.
"""

from __future__ import annotations

import argparse
import json
import time

import torch as th

from marl_lookahead import figure3


def main() -> None:
    parser = argparse.ArgumentParser(description=figure3.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--budget", type=int, default=3200, help="real samples per run")
    parser.add_argument("--gap-iterations", type=int, default=10)
    parser.add_argument("--ppo", type=json.loads, default={}, help="JSON overriding the preset's PPO kwargs")
    parser.add_argument("--trainer", type=json.loads, default={}, help="JSON overriding its Trainer kwargs")
    parser.add_argument("--oracle", action="store_true", help="also run lookahead with model='oracle'")
    parser.add_argument("--out", default="benchmarks/out/toy_lookahead")
    args = parser.parse_args()
    th.set_num_threads(1)
    tic = time.perf_counter()
    result = figure3.compare(
        args.seeds, args.budget, args.oracle, args.gap_iterations, args.out, args.ppo, args.trainer
    )
    print(f"{args.seeds} seeds, budget {args.budget} real samples, {time.perf_counter() - tic:.0f} s")
    lines = result.lines(args.gap_iterations)
    print("\n".join(lines[:-1]))
    print(f"wrote {result.csv} and {result.png}")
    print(lines[-1])


if __name__ == "__main__":
    main()
