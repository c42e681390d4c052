"""Learning curves over seeds: mean and standard error of the deterministic evaluation return.

    python benchmarks/learning.py --env mamujoco/HalfCheetah-2x3-v0 --algo happo,mappo --steps 1000000 \
        --seeds 3 --sb3-reference HalfCheetah-v5 --out benchmarks/out/halfcheetah-2x3

Each run uses ``presets(env, algo)``, with ``--ppo`` / ``--trainer`` JSON replacing top-level keys of its
two parts (the SB3 reference uses the same PPO settings and n_envs on the single-agent env), and is
evaluated every ``--eval-every`` steps (rounded up to whole iterations). Writes
``<out>/curves.csv`` (algo, seed, steps, eval_return, wall_s), ``<out>/summary.csv`` (algo, steps, mean,
stderr, n_seeds) and ``<out>/curves.png``; prints the final returns and wall times.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ALGOS = ("ippo", "mappo", "happo")


def run_one(
    kind: str, env: str, seed: int, steps: int, eval_every: int, eval_episodes: int, overrides: dict
) -> list[dict]:
    """One training run; ``kind`` is an algo or ``sb3:<gym id>``. Returns one row per evaluation."""
    import torch as th

    from marl_lookahead.algos import Trainer, agent_models, presets

    th.set_num_threads(1)
    cfg = presets(env, "happo" if kind.startswith("sb3:") else kind)
    for part in ("ppo", "trainer"):
        cfg[part].update(overrides[part])
    iteration = cfg["trainer"]["n_envs"] * cfg["ppo"]["n_steps"]
    eval_every = iteration * math.ceil(eval_every / iteration)
    if kind.startswith("sb3:"):
        learn, evaluate, steps_done = _sb3_side(kind[4:], cfg, seed, eval_episodes)
    else:
        trainer = Trainer(
            env, agent_models(env, seed=seed, **cfg["ppo"]), seed=seed, verbose=0, **cfg["trainer"]
        )
        learn = trainer.learn
        evaluate = lambda: trainer.evaluate(eval_episodes, seed=10_000 + seed)["mean_return"]  # noqa: E731
        steps_done = lambda: trainer.num_timesteps  # noqa: E731
    rows, wall = [], 0.0
    while True:
        rows.append(
            dict(algo=kind, seed=seed, steps=steps_done(), eval_return=evaluate(), wall_s=round(wall, 2))
        )
        print(
            f"{kind} seed {seed}: {rows[-1]['steps']} steps, return {rows[-1]['eval_return']:.1f}", flush=True
        )
        if steps_done() >= steps:
            return rows
        tic = time.perf_counter()
        learn(eval_every)
        wall += time.perf_counter() - tic  # training time only, evaluations excluded


def _sb3_side(gym_id: str, cfg: dict, seed: int, eval_episodes: int):
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    model = PPO(
        "MlpPolicy",
        make_vec_env(gym_id, n_envs=cfg["trainer"]["n_envs"], seed=seed),
        seed=seed,
        device="cpu",
        **cfg["ppo"],
    )
    eval_env = gym.make(gym_id)
    eval_env.reset(seed=10_000 + seed)

    def learn(n: int) -> None:
        model.learn(n, reset_num_timesteps=False)

    def evaluate() -> float:
        return float(evaluate_policy(model, eval_env, n_eval_episodes=eval_episodes, deterministic=True)[0])

    return learn, evaluate, lambda: model.num_timesteps


def summarize(rows: list[dict]) -> list[dict]:
    """Mean and standard error over seeds of each algo's k-th evaluation."""
    out = []
    for algo in dict.fromkeys(r["algo"] for r in rows):
        by_seed: dict[int, list[dict]] = {}
        for r in rows:
            if r["algo"] == algo:
                by_seed.setdefault(r["seed"], []).append(r)
        for k in range(min(len(v) for v in by_seed.values())):
            values = np.array([v[k]["eval_return"] for v in by_seed.values()])
            stderr = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else 0.0
            out.append(
                dict(
                    algo=algo,
                    steps=int(np.mean([v[k]["steps"] for v in by_seed.values()])),
                    mean=float(values.mean()),
                    stderr=float(stderr),
                    n_seeds=len(values),
                    wall_s=float(np.mean([v[k]["wall_s"] for v in by_seed.values()])),
                )
            )
    return out


def plot(summary: list[dict], env: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for algo in dict.fromkeys(r["algo"] for r in summary):
        rs = [r for r in summary if r["algo"] == algo]
        x = np.array([r["steps"] for r in rs])
        m, s = np.array([r["mean"] for r in rs]), np.array([r["stderr"] for r in rs])
        ax.plot(x, m, label=f"{algo} (n={rs[0]['n_seeds']})")
        ax.fill_between(x, m - s, m + s, alpha=0.25)
    ax.set(xlabel="env steps", ylabel="evaluation return", title=env)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", required=True)
    parser.add_argument("--algo", default="happo", help=f"comma-separated, from {ALGOS}")
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1")
    parser.add_argument("--eval-every", type=int, default=None, help="default: steps / 20")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--ppo", type=json.loads, default={}, help='JSON overriding the preset\'s PPO kwargs')
    parser.add_argument("--trainer", type=json.loads, default={}, help="JSON overriding its Trainer kwargs")
    parser.add_argument("--sb3-reference", default=None, help="single-agent gym id, e.g. HalfCheetah-v5")
    parser.add_argument("--workers", type=int, default=1, help="runs in parallel processes")
    parser.add_argument("--out", default="benchmarks/out/learning")
    args = parser.parse_args()
    algos = args.algo.split(",")
    bad = [a for a in algos if a not in ALGOS]
    if bad:
        parser.error(f"--algo {bad} not allowed; use {ALGOS}")
    kinds = algos + ([f"sb3:{args.sb3_reference}"] if args.sb3_reference else [])
    eval_every = args.eval_every or max(1, args.steps // 20)
    overrides = {"ppo": args.ppo, "trainer": args.trainer}
    jobs = [
        (k, args.env, s, args.steps, eval_every, args.eval_episodes, overrides)
        for k in kinds
        for s in range(args.seeds)
    ]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = [row for result in pool.map(run_one, *zip(*jobs)) for row in result]
    out = Path(args.out)
    os.makedirs(out, exist_ok=True)
    summary = summarize(rows)
    write_csv(out / "curves.csv", rows)
    write_csv(out / "summary.csv", summary)
    plot(summary, args.env, out / "curves.png")
    for algo in kinds:
        last = [r for r in summary if r["algo"] == algo][-1]
        print(
            f"{algo}: final return {last['mean']:.1f} +- {last['stderr']:.1f} (SE, {last['n_seeds']} seeds) at "
            f"{last['steps']} steps, training wall time {last['wall_s']:.0f} s per run"
        )
    print(f"wrote {out / 'curves.csv'}, {out / 'summary.csv'}, {out / 'curves.png'}")


if __name__ == "__main__":
    main()
