"""Steps per second of the discrete benchmark wrappers vs the env they wrap, side by side in one run.

  MPE simple_spread (N=3, discrete): ours ``marl_lookahead.make("mpe/simple_spread-v3")`` vs
      mpe2's own ``parallel_env()`` of that task used directly (``simple_spread_v3``, or ``simple_spread_v4``
      on mpe2 >= 1.2);
  GRF academy_3_vs_1_with_keeper (3 agents, when gfootball is installed): ours
      ``marl_lookahead.make("grf/academy_3_vs_1_with_keeper-v0")`` vs
      ``gfootball.env.create_environment(..., representation="simple115v2")`` used directly.

Both sides get the same random joint actions (drawn up front from one seeded generator, cycled) and
reset when an episode ends; the columns are timed in interleaved rounds and each reports its best round
(the least disturbed by other load on the machine). One step = one joint step of all agents.

    python benchmarks/discrete_env_throughput.py            # ~1 minute
    python benchmarks/discrete_env_throughput.py --quick    # a smoke run
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from typing import Any

import numpy as np
from env_throughput import POOL, best_of, time_parallel  # run as a script from benchmarks/

import marl_lookahead as ml


def _time_gym(env: Any, actions: np.ndarray, steps: int) -> float:
    """Steps/s of an old-API gym env (gfootball: ``step -> (obs, reward, done, info)``)."""
    env.reset()
    start = time.perf_counter()
    for i in range(steps):
        if env.step(actions[i % POOL])[2]:
            env.reset()
    return steps / (time.perf_counter() - start)


def _actions(agents: list[str], n_actions: int) -> tuple[list[dict[str, int]], np.ndarray]:
    """The same random joint actions as agent dicts (ours, mpe2) and as an array (gfootball)."""
    joint = np.random.default_rng(0).integers(n_actions, size=(POOL, len(agents)))
    return [dict(zip(agents, map(int, row))) for row in joint], joint


def measure_mpe(steps: int, rounds: int) -> dict[str, float]:
    from marl_lookahead.envs.mpe import mpe2_module

    ours, direct = ml.make("mpe/simple_spread-v3"), mpe2_module(3).parallel_env()
    per_agent, _ = _actions(ours.possible_agents, 5)
    return best_of(
        {
            "ours": lambda: time_parallel(ours, per_agent, steps),
            "direct": lambda: time_parallel(direct, per_agent, steps),
        },
        rounds,
    )


def measure_grf(steps: int, rounds: int) -> dict[str, float] | None:
    try:
        import gfootball.env as football
    except ImportError:
        return None
    ours = ml.make("grf/academy_3_vs_1_with_keeper-v0")
    direct = football.create_environment(
        env_name="academy_3_vs_1_with_keeper", representation="simple115v2", number_of_left_players_agent_controls=3
    )
    per_agent, joint = _actions(ours.possible_agents, 19)
    return best_of(
        {"ours": lambda: time_parallel(ours, per_agent, steps), "direct": lambda: _time_gym(direct, joint, steps)},
        rounds,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds (best reported)")
    parser.add_argument("--quick", action="store_true", help="1 round at 1/10 of the steps")
    args = parser.parse_args()
    rounds, scale = (1, 0.1) if args.quick else (args.rounds, 1.0)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"python {platform.python_version()}"
    )
    print(f"{rounds} interleaved rounds, best round; joint steps/s (higher is better)\n")
    header = f"{'env':40s}{'ours':>10s}{'direct':>10s}{'ours/direct':>13s}"
    print(header)
    print("-" * len(header))
    cases = [
        ("mpe/simple_spread-v3 (mpe2)", measure_mpe, 20000),
        ("grf/academy_3_vs_1_with_keeper-v0", measure_grf, 2000),
    ]
    for name, measure, steps in cases:
        rates = measure(max(20, int(steps * scale)), rounds)
        if rates is None:
            print(f"{name:40s}  skipped: gfootball is not installed (make grf)")
            continue
        ratio = rates["ours"] / rates["direct"]
        print(f"{name:40s}{rates['ours']:10.0f}{rates['direct']:10.0f}{ratio:13.2f}")


if __name__ == "__main__":
    main()
