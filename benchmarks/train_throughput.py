"""Training throughput: HAPPO on MA-MuJoCo HalfCheetah 2x3 vs SB3 PPO on HalfCheetah-v5, side by side.

Both sides use the same per-agent network (3x128 ReLU actor, 3x128 ReLU critic), rollout size
(n_envs x n_steps), epochs and minibatches, and the same torch thread count; the critic takes the
agents' epochs and minibatch size (the Trainer's default). Runs alternate (HAPPO, PPO, HAPPO, PPO,
...) so machine noise hits both; each side's best run (the least disturbed by other load) is reported,
with the split between rollout and update time of that run. Sides: ``happo`` (default vector env:
native for MA-MuJoCo), ``ppo`` (SB3), ``--mappo`` adds ``mappo``, ``--batched`` adds ``happo-batched``
(``batched_actors=True``), ``--sync`` adds ``happo-sync`` (``vec="sync"``), ``--ppo-fused`` adds
``ppo-fused`` (SB3 PPO with the fused Adam our default models use; plain ``ppo`` is SB3's default Adam).
``--mappo-unstacked`` adds ``mappo-unstacked`` (MAPPO's agents one after another, ``stack_agents=False``),
``--twin-free`` adds ``twin-free`` (lookahead-HAPPO with ``forecast="last_step"``, no model).
Targets: HAPPO >= 1.0x SB3 PPO, MAPPO >= 1.1x. The grl2 settings are ``--epochs 5 --minibatches 40``.
``--cpu-time`` times every run by this process's CPU time (``time.process_time``: every side, the
native vector env's threads included, runs in this process), which holds under other load on the
machine; the default is wall time.

``--scaling`` instead measures how cost grows (HAPPO, HAPPO with batched actors and SB3 PPO, each
env's steps/s): against ``n_envs`` in ``--scaling-envs`` (HalfCheetah 2x3 vs HalfCheetah-v5) and
against the number of agents (HalfCheetah 2x3 / 6x1 vs HalfCheetah-v5, Humanoid 9|8 / 17x1 vs
Humanoid-v5, at ``--n-envs``), with ``--n-steps`` per iteration; it prints a table, writes
``--scaling-csv`` and plots ``--scaling-png``.

``--lookahead`` adds a third side, lookahead-HAPPO with the same settings and ``LookaheadConfig``
defaults (``--lookahead-kwargs`` JSON overrides them), and reports its wall time per real step
relative to HAPPO (target <= 2x) with the split into model fit, model rollout, lookahead update, real
rollout and real update. Its warm-up (``--lookahead-warmup`` real steps, default one iteration; use
the default 50000 to time a full replay buffer) and the iteration with the first, full model fit
are not timed.

    python benchmarks/train_throughput.py --iterations 3 --repeats 3
    python benchmarks/train_throughput.py --env mamujoco/Ant-2x4-v0 --sb3-env Ant-v5 --mappo --batched
    python benchmarks/train_throughput.py --epochs 15 --lookahead   # the HalfCheetah 2x3 preset's epochs
    python benchmarks/train_throughput.py --scaling --n-steps 50 --iterations 2 --repeats 3

The last line is machine-readable: ``happo_sps=<x> ppo_sps=<y> ratio=<x/y>``, followed by
``lookahead_sps=<z> overhead=<x/z>`` with ``--lookahead``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from torch import nn

from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models

CLOCK = [time.perf_counter]  # the clock of every timed run: wall time, or with --cpu-time this process's CPU time


class PhaseTimer(BaseCallback):
    """Wall time spent collecting rollouts (the rest of ``learn`` is the update), and the sums of a
    Trainer's per-phase ``times``."""

    def __init__(self) -> None:
        super().__init__()
        self.rollout_s = 0.0
        self.phases: dict[str, float] = {}

    def _on_rollout_start(self) -> None:
        self._start = CLOCK[0]()

    def _on_rollout_end(self) -> None:
        self.rollout_s += CLOCK[0]() - self._start

    def _on_step(self) -> bool:
        for phase, seconds in getattr(self.model, "times", {}).items():
            self.phases[phase] = self.phases.get(phase, 0.0) + seconds
        return True


def shared_kwargs(args: argparse.Namespace, n_envs: int) -> dict:
    batch = n_envs * args.n_steps
    return dict(
        learning_rate=5e-4,
        n_steps=args.n_steps,
        batch_size=batch // args.minibatches,
        n_epochs=args.epochs,
        clip_range=0.2,
        ent_coef=0.01,
        max_grad_norm=10.0,
        gamma=0.99,
        gae_lambda=0.95,
        policy_kwargs=dict(net_arch=[128, 128, 128], activation_fn=nn.ReLU, log_std_init=-1.0),
    )


def time_learn(learn, steps: int, timer: PhaseTimer) -> tuple[float, float, float, dict[str, float]]:
    timer.rollout_s, timer.phases = 0.0, {}
    start = CLOCK[0]()
    learn(steps, timer)
    total = CLOCK[0]() - start
    return steps / total, timer.rollout_s, total - timer.rollout_s, dict(timer.phases)


CRITIC = dict(net_arch=[128, 128, 128], activation="relu", learning_rate=5e-4, max_grad_norm=10.0)


def make_trainer(
    env: str,
    args: argparse.Namespace,
    algo: str = "happo",
    n_envs: int | None = None,
    lookahead: LookaheadConfig | bool = False,
    **options,
) -> Trainer:
    """A Trainer with the benchmark's PPO settings; the critic follows the agents' epochs/minibatches."""
    n_envs = n_envs or args.n_envs
    models = agent_models(env, seed=0, **shared_kwargs(args, n_envs))
    return Trainer(
        env, models, algo, n_envs=n_envs, seed=0, critic_kwargs=CRITIC, verbose=0, lookahead=lookahead,
        threads=args.threads, **options,
    )  # fmt: skip


def make_ppo(sb3_env: str, args: argparse.Namespace, n_envs: int | None = None, fused: bool = False) -> PPO:
    n_envs = n_envs or args.n_envs
    kwargs = shared_kwargs(args, n_envs)
    if fused:
        kwargs["policy_kwargs"]["optimizer_kwargs"] = {"eps": 1e-5, "fused": True}
    return PPO("MlpPolicy", make_vec_env(sb3_env, n_envs=n_envs, seed=0), seed=0, device="cpu", **kwargs)


def learner(side: Trainer | PPO) -> Callable[[int, PhaseTimer], object]:
    if isinstance(side, PPO):
        return lambda steps, cb: side.learn(steps, callback=cb, reset_num_timesteps=False)
    return lambda steps, cb: side.learn(steps, callback=cb)


def run_sides(
    sides: dict[str, Callable], untimed: dict[str, int], batches: dict[str, int], args: argparse.Namespace
) -> dict[str, list[tuple[float, float, float, dict[str, float]]]]:
    """Warm each side up for ``untimed`` iterations, then ``args.repeats`` alternating timed runs of
    ``args.iterations`` iterations each (``batches``: env steps per iteration of each side)."""
    timer = PhaseTimer()
    for name, learn in sides.items():  # warm-up iterations, not timed
        learn(untimed.get(name, 1) * batches[name], timer)
    results: dict[str, list] = {name: [] for name in sides}
    for _ in range(args.repeats):
        for name, learn in sides.items():
            results[name].append(time_learn(learn, args.iterations * batches[name], timer))
    return results


def scaling(args: argparse.Namespace) -> None:
    """Env steps/s of HAPPO and SB3 PPO against n_envs and against the number of agents."""
    rows = []  # (sweep, x, case, happo_sps, ppo_sps, happo_batched_sps)
    cases = [("n_envs", n, "mamujoco/HalfCheetah-2x3-v0", "HalfCheetah-v5", n) for n in args.scaling_envs]
    cases += [
        ("agents", None, env, sb3, args.n_envs)
        for env, sb3 in (
            ("mamujoco/HalfCheetah-2x3-v0", "HalfCheetah-v5"),
            ("mamujoco/HalfCheetah-6x1-v0", "HalfCheetah-v5"),
            ("mamujoco/Humanoid-9|8-v0", "Humanoid-v5"),
            ("mamujoco/Humanoid-17x1-v0", "Humanoid-v5"),
        )
    ]
    for sweep, x, env, sb3, n_envs in cases:
        trainer, ppo = make_trainer(env, args, n_envs=n_envs), make_ppo(sb3, args, n_envs)
        batched = make_trainer(env, args, n_envs=n_envs, batched_actors=True)
        x = len(trainer.models) if x is None else x
        sides = {"happo": learner(trainer), "ppo": learner(ppo), "batched": learner(batched)}
        results = run_sides(sides, {}, dict.fromkeys(sides, n_envs * args.n_steps), args)
        best = {name: max(r[0] for r in runs) for name, runs in results.items()}  # best run
        rows.append((sweep, x, env, best["happo"], best["ppo"], best["batched"]))
        print(
            f"{sweep:7s} {x:4d}  {env:30s} HAPPO {best['happo']:8.0f}  SB3 PPO ({sb3}) {best['ppo']:8.0f}  "
            f"ratio {best['happo'] / best['ppo']:.2f}  batched actors {best['batched']:8.0f}",
            flush=True,
        )
        for side in (trainer, batched):
            side.close()
        ppo.env.close()
    with open(args.scaling_csv, "w") as f:
        f.write("sweep,x,env,happo_sps,ppo_sps,ratio,happo_batched_sps\n")
        f.writelines(f"{s},{x},{e},{h:.0f},{p:.0f},{h / p:.3f},{b:.0f}\n" for s, x, e, h, p, b in rows)
    plot_scaling(rows, args)


def plot_scaling(rows: list[tuple], args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    envs = [r for r in rows if r[0] == "n_envs"]
    for column, label in ((3, "HAPPO, HalfCheetah 2x3"), (5, "HAPPO, batched actors"), (4, "SB3 PPO, HalfCheetah-v5")):
        left.plot([r[1] for r in envs], [r[column] for r in envs], "o-", label=label)
    left.set(xscale="log", xlabel="n_envs", ylabel="env steps/s", title=f"{args.n_steps} steps per env per iteration")
    left.legend()
    agents = [r for r in rows if r[0] == "agents"]
    names = [r[2].split("/")[1].rsplit("-", 1)[0] for r in agents]
    positions = np.arange(len(agents))
    right.bar(positions - 0.27, [r[3] for r in agents], 0.27, label="HAPPO (ours)")
    right.bar(positions, [r[5] for r in agents], 0.27, label="HAPPO, batched actors")
    right.bar(positions + 0.27, [r[4] for r in agents], 0.27, label="SB3 PPO, single agent")
    right.set_xticks(positions, [f"{n}\n({r[1]} agents)" for n, r in zip(names, agents)], fontsize=8)
    right.set(ylabel="env steps/s", yscale="log", title=f"{args.n_envs} envs")
    right.legend()
    fig.tight_layout()
    fig.savefig(args.scaling_png, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="mamujoco/HalfCheetah-2x3-v0")
    parser.add_argument("--sb3-env", default="HalfCheetah-v5")
    parser.add_argument("--n-envs", type=int, default=20)
    parser.add_argument("--n-steps", type=int, default=200)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--minibatches", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations per run")
    parser.add_argument("--repeats", type=int, default=3, help="alternating runs of each side")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--mappo", action="store_true", help="add a MAPPO side")
    parser.add_argument("--mappo-unstacked", action="store_true", help="add MAPPO with stack_agents=False")
    parser.add_argument("--twin-free", action="store_true", help="add lookahead-HAPPO with forecast='last_step'")
    parser.add_argument(
        "--cpu-time", action="store_true", help="time by this process's CPU time (all sides run in it), not wall"
    )
    parser.add_argument("--batched", action="store_true", help="add HAPPO with batched_actors=True")
    parser.add_argument("--sync", action="store_true", help="add HAPPO on the sync vector env")
    parser.add_argument("--ppo-fused", action="store_true", help="add SB3 PPO with fused Adam")
    parser.add_argument("--lookahead", action="store_true", help="add a lookahead-HAPPO side")
    parser.add_argument("--lookahead-kwargs", type=json.loads, default={}, help="JSON for LookaheadConfig")
    parser.add_argument("--lookahead-warmup", type=int, default=None, help="default: one iteration")
    parser.add_argument("--scaling", action="store_true", help="measure steps/s against n_envs and agents")
    parser.add_argument("--scaling-envs", type=lambda text: [int(n) for n in text.split(",")], default=[1, 4, 16, 64])
    parser.add_argument("--scaling-csv", default="benchmarks/results/train-scaling.csv")
    parser.add_argument("--scaling-png", default="benchmarks/results/train-scaling.png")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    if args.cpu_time:
        CLOCK[0] = time.process_time
    if args.scaling:
        scaling(args)
        return
    batch = args.n_envs * args.n_steps
    trainer = make_trainer(args.env, args)
    ppo = make_ppo(args.sb3_env, args)
    sides = {"happo": learner(trainer), "ppo": learner(ppo)}
    others = []
    if args.mappo:
        others.append(("mappo", make_trainer(args.env, args, "mappo")))
    if args.mappo_unstacked:
        unstacked = make_trainer(args.env, args, "mappo")
        unstacked.on_policy_config = dataclasses.replace(unstacked.on_policy_config, stack_agents=False)
        others.append(("mappo-unstacked", unstacked))
    if args.batched:
        others.append(("happo-batched", make_trainer(args.env, args, batched_actors=True)))
    if args.sync:
        others.append(("happo-sync", make_trainer(args.env, args, vec="sync")))
    sides.update({name: learner(side) for name, side in others})
    if args.ppo_fused:
        ppo_fused = make_ppo(args.sb3_env, args, fused=True)
        sides["ppo-fused"] = learner(ppo_fused)
    untimed = {}
    if args.lookahead:
        warmup = math.ceil((args.lookahead_warmup or batch) / batch)  # iterations
        config = LookaheadConfig.from_dict({"warmup_steps": warmup * batch, **args.lookahead_kwargs})
        lookahead = make_trainer(args.env, args, lookahead=config)
        sides["lookahead"] = learner(lookahead)
        untimed["lookahead"] = warmup + 1  # plain warm-up, then the iteration with the first (full) fit
    if args.twin_free:
        free = make_trainer(args.env, args, lookahead=LookaheadConfig(forecast="last_step"))
        others.append(("twin-free", free))
        sides["twin-free"] = learner(free)
    results = run_sides(sides, untimed, dict.fromkeys(sides, batch), args)

    print(
        f"{args.env} HAPPO ({len(trainer.models)} agents) vs SB3 PPO on {args.sb3_env}: {args.n_envs} envs x "
        f"{args.n_steps} steps, {args.epochs} epochs, {args.minibatches} minibatch(es), {args.threads} thread(s)"
    )
    print(f"{'':14} {'steps/s':>9} {'rollout s/it':>13} {'update s/it':>12} {'vs ppo':>7}")
    best_runs = {name: max(runs, key=lambda run: run[0]) for name, runs in results.items()}
    best = {name: run[0] for name, run in best_runs.items()}  # the best run's steps/s
    for name, run in best_runs.items():
        rollout, update = run[1] / args.iterations, run[2] / args.iterations
        print(f"{name:14} {best[name]:9.0f} {rollout:13.3f} {update:12.3f} {best[name] / best['ppo']:7.2f}")
    trainer.close()
    for _, side in others:
        side.close()
    line = f"happo_sps={best['happo']:.0f} ppo_sps={best['ppo']:.0f} ratio={best['happo'] / best['ppo']:.3f}"
    if args.mappo:
        line += f" mappo_sps={best['mappo']:.0f} mappo_ratio={best['mappo'] / best['ppo']:.3f}"
    if args.lookahead:
        lookahead.close()
        phases = list(results["lookahead"][0][3])
        split = {p: statistics.median(r[3][p] for r in results["lookahead"]) / args.iterations for p in phases}
        total = sum(split.values())
        print(
            "lookahead-HAPPO seconds per iteration: "
            + ", ".join(f"{p} {s:.3f} ({s / total:.0%})" for p, s in split.items())
        )
        overhead = best["happo"] / best["lookahead"]
        print(f"lookahead-HAPPO wall time per real step: {overhead:.2f}x HAPPO's (target <= 2x)")
        line += f" lookahead_sps={best['lookahead']:.0f} overhead={overhead:.3f}"
    if args.twin_free:
        line += f" twin_free_overhead={best['happo'] / best['twin-free']:.3f}"
    print(line)


if __name__ == "__main__":
    main()
