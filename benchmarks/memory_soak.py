"""Resident-memory soak: a plain (lookahead-free) Trainer on a toy game for 200 iterations.

The toy preset (64 one-step envs per iteration, HAPPO), CSV logging and a checkpoint every
``--checkpoint-every`` iterations (atomic, keeping 2) as in a long run. Resident memory
(``/proc/self/statm``) is read after every iteration; the first ``--warmup`` iterations fill
allocator pools and torch caches and are not counted. Target: growth < 50 MB over the rest.

    python benchmarks/memory_soak.py [--iterations 200] [--warmup 20] [--env toy/TwoVariable-v0]

The last line is machine-readable: ``growth_mb=<x> slope_mb_per_100_iterations=<y> target_mb=50 ok=<bool>``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch as th

from marl_lookahead.algos import Trainer, agent_models, presets
from marl_lookahead.runs import save_checkpoint

TARGET_MB = 50.0


def resident_mb() -> float:
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def soak(env_id: str, iterations: int, checkpoint_every: int, log_dir: Path) -> list[float]:
    """Resident memory (MB) after each of ``iterations`` training iterations."""
    preset = presets(env_id, algo="happo")
    models = agent_models(env_id, seed=0, **preset["ppo"])
    trainer = Trainer(env_id, models, seed=0, log_dir=str(log_dir), log_formats=("csv",), **preset["trainer"])
    samples: list[float] = []

    def on_iteration(_locals: dict, _globals: dict) -> bool:
        samples.append(resident_mb())
        if len(samples) % checkpoint_every == 0:
            save_checkpoint(trainer, log_dir / "checkpoints" / f"step-{trainer.num_timesteps:010d}", keep=2)
        return True

    with trainer:
        trainer.learn(iterations * trainer.n_envs * trainer.n_steps, callback=on_iteration)
    return samples[:iterations]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="toy/TwoVariable-v0")
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20, help="first iterations not counted")
    parser.add_argument("--checkpoint-every", type=int, default=10, help="iterations between checkpoints")
    args = parser.parse_args()
    if not 0 < args.warmup < args.iterations:
        parser.error(f"--warmup must be in (0, --iterations={args.iterations}), got {args.warmup}")
    th.set_num_threads(1)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        samples = np.array(soak(args.env, args.iterations, args.checkpoint_every, Path(folder)))
    counted = samples[args.warmup :]
    growth = counted[-1] - counted[0]
    slope = np.polyfit(np.arange(counted.size), counted, 1)[0] * 100
    print(
        f"{args.env}, plain HAPPO, {args.iterations} iterations in {time.perf_counter() - start:.1f} s "
        f"(checkpoint every {args.checkpoint_every})"
    )
    print(
        f"resident memory: {samples[0]:.1f} MB after iteration 1, {counted[0]:.1f} MB after iteration "
        f"{args.warmup + 1}, {counted[-1]:.1f} MB at the end, peak {samples.max():.1f} MB"
    )
    for k in range(args.warmup, args.iterations, max(args.iterations // 10, 1)):
        print(f"  iteration {k + 1:>4}: {samples[k]:8.1f} MB")
    print(
        f"growth_mb={growth:.2f} slope_mb_per_100_iterations={slope:.2f} target_mb={TARGET_MB:g} "
        f"ok={growth < TARGET_MB}"
    )


if __name__ == "__main__":
    main()
