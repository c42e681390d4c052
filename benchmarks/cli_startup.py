"""CPU time of ``marl-lookahead --help`` against ``python -c "import numpy"``, as a ratio.

Each command runs in a fresh interpreter (this one's ``sys.executable``), interleaved over ``--rounds``
rounds; a child's CPU time is its user + system time (``resource.getrusage(RUSAGE_CHILDREN)``), which
other load on the machine inflates far less than wall time. Reports each command's median and the
ratio of the medians; exits 1 when the ratio is above ``--max-ratio`` (the target: 4).

    python benchmarks/cli_startup.py
    python benchmarks/cli_startup.py --rounds 10 --max-ratio 4
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys

COMMANDS = {
    "import numpy": [sys.executable, "-c", "import numpy"],
    "marl-lookahead --help": [sys.executable, "-m", "marl_lookahead", "--help"],
    "marl-lookahead train --help": [sys.executable, "-m", "marl_lookahead", "train", "--help"],
}


def cpu_seconds(command: list[str]) -> float:
    """User + system CPU seconds of one run of ``command`` (its output discarded)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7, help="interleaved runs of each command")
    parser.add_argument("--max-ratio", type=float, default=4.0, help="exit 1 above this ratio")
    args = parser.parse_args()
    samples: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(args.rounds):
        for name, command in COMMANDS.items():
            samples[name].append(cpu_seconds(command))
    base = statistics.median(samples["import numpy"])
    print(f"python {sys.version.split()[0]}, {args.rounds} rounds, load average {os.getloadavg()[0]:.2f}")
    print(f"{'command':<30} {'median CPU s':>12} {'ratio':>7}")
    worst = 0.0
    for name, values in samples.items():
        ratio = statistics.median(values) / base
        worst = max(worst, ratio)
        print(f"{name:<30} {statistics.median(values):>12.3f} {ratio:>7.2f}")
    if worst > args.max_ratio:
        print(f"FAIL: {worst:.2f}x the CPU time of `import numpy` (target <= {args.max_ratio:g}x)")
        return 1
    print(f"ok: at most {worst:.2f}x the CPU time of `import numpy` (target <= {args.max_ratio:g}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
