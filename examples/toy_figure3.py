"""The paper's Figure 3: MAPPO vs lookahead-MAPPO on the two-variable game, as curves and as optimisation
paths over the reward landscape.

    python examples/toy_figure3.py [--seeds 6] [--budget 1600] [--out runs/figure3]
"""

import argparse

from marl_lookahead import figure3

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=6)
    parser.add_argument("--budget", type=int, default=1600, help="real samples per run")
    parser.add_argument("--out", default="runs/figure3")
    args = parser.parse_args()
    result = figure3.compare(seeds=args.seeds, budget=args.budget, out=args.out)
    print("\n".join(result.lines(gap_iterations=10)))
    print(f"plot: {result.png}")
