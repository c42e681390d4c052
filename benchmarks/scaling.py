"""Scaling out on Ray (issue 16), measured side by side in one run.

(a) A slow env, ``n`` copies stepped by the sync backend (one process) and by the ray backend with 1 and
    2 actors (``envs_per_actor = n`` and ``n / 2``): GRF's ``academy_3_vs_1_with_keeper`` when gfootball
    is installed, else ``toy/SlowLanes-v0`` (2.5 ms of CPU per step, about one GRF step). Interleaved
    rounds, best round per side (the one least disturbed by other load). Also the per-call overhead of
    an actor step: ``toy/SlowLanes-v0`` with ``step_cost=0`` and one copy, ray minus sync, per call.
(b) A sweep of 4 short toy trials (2 algos x 2 seeds, the toy preset: 64 one-step episodes per
    iteration), ``backend="local"`` (2 spawned processes) vs
    ``backend="ray"`` (the embedded Ray of this run, 2 CPUs), wall time of ``ml.sweep``.
(c) On paper: what the paper's GRF table (3 scenarios x 5 methods x 5 seeds, 10M steps each) would take
    env-bound on ``--nodes`` nodes of ``--cores`` cores, at the per-core rate of (a) and its 2-actor
    efficiency.

    python benchmarks/scaling.py            # ~3 minutes
    python benchmarks/scaling.py --quick    # a smoke run
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import shutil
import tempfile
import time

import numpy as np

import marl_lookahead as ml
from marl_lookahead.optional import init_ray

GRF_TABLE = {"scenarios": 3, "methods": 5, "seeds": 5, "steps": 10_000_000}


def env_case() -> tuple[str, dict]:
    if importlib.util.find_spec("gfootball") is not None:
        return "grf/academy_3_vs_1_with_keeper-v0", {}
    return "toy/SlowLanes-v0", {}


def random_actions(vec, info, rng) -> dict[str, np.ndarray]:
    """Uniform actions, under the action masks where the env gives them."""
    masks = info.get("action_masks")
    if masks is None:
        return {a: np.stack([vec.action_space(a).sample() for _ in range(vec.num_envs)]) for a in vec.possible_agents}
    return {a: np.array([rng.choice(np.flatnonzero(m)) for m in masks[a]]) for a in vec.possible_agents}


def steps_per_second(vec, calls: int, rng) -> float:
    """Env steps per second of ``calls`` vector steps (after one warm-up step)."""
    _, info = vec.reset(seed=0)
    _, _, _, _, info = vec.step(random_actions(vec, info, rng))
    actions = []
    tic = time.perf_counter()
    for _ in range(calls):
        actions = random_actions(vec, info, rng)
        _, _, _, _, info = vec.step(actions)
    return calls * vec.num_envs / (time.perf_counter() - tic)


def best_of(sides: dict, measure, rounds: int, pick=max) -> dict[str, float]:
    """``pick`` (max or min) over interleaved rounds of ``measure(vec, rng)`` per side; closes the sides."""
    rng, best = np.random.default_rng(0), {}
    try:
        for _ in range(rounds):
            for name, vec in sides.items():
                value = measure(vec, rng)
                best[name] = pick(best.get(name, value), value)
    finally:
        for vec in sides.values():
            vec.close()
    return best


def measure_envs(env_id: str, kwargs: dict, n: int, calls: int, rounds: int) -> dict[str, float]:
    sides = {
        "sync": ml.make_vec(env_id, n, backend="sync", seed=0, **kwargs),
        "ray 1 actor": ml.make_vec(env_id, n, backend="ray", seed=0, envs_per_actor=n, **kwargs),
        "ray 2 actors": ml.make_vec(env_id, n, backend="ray", seed=0, envs_per_actor=n // 2, **kwargs),
    }
    return best_of(sides, lambda vec, rng: steps_per_second(vec, calls, rng), rounds)


def measure_overhead(calls: int, rounds: int) -> dict[str, float]:
    """Seconds per vector step of one copy with no env cost: sync and ray."""
    sides = {
        "sync": ml.make_vec("toy/SlowLanes-v0", 1, backend="sync", seed=0, step_cost=0.0),
        "ray": ml.make_vec("toy/SlowLanes-v0", 1, backend="ray", seed=0, step_cost=0.0),
    }
    return best_of(sides, lambda vec, rng: 1.0 / steps_per_second(vec, calls, rng), rounds, pick=min)


def measure_sweeps(storage: str, steps: int) -> dict[str, float]:
    spec = {
        "envs": ["toy/TwoVariable-v0"],
        "algos": ["mappo", "happo"],
        "seeds": 2,
        "steps": steps,
        "eval": {"every": steps // 2, "episodes": 5},
        "preset": "paper",
        "storage": storage,
    }
    out = {}
    for backend in ("local", "ray"):
        tic = time.perf_counter()
        ml.sweep({**spec, "name": backend, "backend": backend, "workers": 2}, echo=lambda _: None)
        out[backend] = time.perf_counter() - tic
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--nodes", type=int, default=16)
    parser.add_argument("--cores", type=int, default=16, help="cores per node in the estimate (c)")
    args = parser.parse_args()
    calls, rounds, sweep_steps = (20, 1, 512) if args.quick else (200, 3, 16384)
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average "
        f"{os.getloadavg()[0]:.2f} at start"
    )
    tic = time.perf_counter()
    init_ray(num_cpus=2)
    print(f"embedded Ray started in {time.perf_counter() - tic:.1f} s")

    env_id, kwargs = env_case()
    rates = measure_envs(env_id, kwargs, args.n_envs, calls, rounds)
    print(f"\n(a) {env_id}, {args.n_envs} copies, env steps/s (best of {rounds} rounds of {calls} vector steps)")
    for name, rate in rates.items():
        print(f"  {name:<13} {rate:8.0f}  {rate / rates['sync']:.2f}x sync")
    efficiency = rates["ray 2 actors"] / (2 * rates["ray 1 actor"])
    print(f"  2 actors vs 1: {rates['ray 2 actors'] / rates['ray 1 actor']:.2f}x ({efficiency:.0%} of linear)")
    overhead = measure_overhead(calls * 5, rounds)
    per_call = overhead["ray"] - overhead["sync"]
    print(
        f"  per-call overhead of an actor step (1 copy, no env cost): {per_call * 1e3:.2f} ms "
        f"(ray {overhead['ray'] * 1e3:.2f} ms vs sync {overhead['sync'] * 1e3:.3f} ms per step)"
    )

    storage = tempfile.mkdtemp(prefix="scaling-")
    try:
        walls = measure_sweeps(storage, sweep_steps)
    finally:
        shutil.rmtree(storage, ignore_errors=True)
    print(
        f"\n(b) sweep of 4 trials (toy/TwoVariable-v0, {sweep_steps} steps each, 2 at a time): local "
        f"{walls['local']:.1f} s, ray {walls['ray']:.1f} s ({walls['ray'] / walls['local']:.2f}x local)"
    )

    runs = GRF_TABLE["scenarios"] * GRF_TABLE["methods"] * GRF_TABLE["seeds"]
    total = runs * GRF_TABLE["steps"]
    per_core = rates["ray 1 actor"]  # one actor = one core stepping its copies
    cluster = args.nodes * args.cores * per_core * efficiency
    print(
        f"\n(c) the paper's GRF table: {runs} runs x {GRF_TABLE['steps']:,} steps = {total:,} env steps; "
        f"at {per_core:.0f} steps/s per core and {efficiency:.0%} efficiency on {args.nodes} nodes x {args.cores} "
        f"cores: {cluster:,.0f} steps/s, {total / cluster / 3600:.1f} h env-bound "
        f"({total / per_core / 3600:,.0f} h on one core)"
    )


if __name__ == "__main__":
    main()
