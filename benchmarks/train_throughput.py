"""Training throughput: HAPPO on MA-MuJoCo HalfCheetah 2x3 vs SB3 PPO on HalfCheetah-v5, side by side.

Both sides use the same per-agent network (3x128 ReLU actor, 3x128 ReLU critic), rollout size
(n_envs x n_steps), epochs and minibatches, and the same torch thread count. Runs alternate
(HAPPO, PPO, HAPPO, PPO, ...) so machine noise hits both; the median env steps/s of each is reported,
with the split between rollout and update time. Target: HAPPO >= 0.8x SB3 PPO.

``--lookahead`` adds a third side, lookahead-HAPPO with the same settings and ``LookaheadConfig``
defaults (``--lookahead-kwargs`` JSON overrides them), and reports its wall time per real step
relative to HAPPO (target <= 2x) with the split into model fit, model rollout, lookahead update, real
rollout and real update. Its warm-up (``--lookahead-warmup`` real steps, default one iteration; use
the default 50000 to time a full replay buffer) and the iteration with the first, full model fit
are not timed.

    python benchmarks/train_throughput.py --iterations 3 --repeats 3
    python benchmarks/train_throughput.py --epochs 15 --lookahead   # the HalfCheetah 2x3 preset's epochs

The last line is machine-readable: ``happo_sps=<x> ppo_sps=<y> ratio=<x/y>``, followed by
``lookahead_sps=<z> overhead=<x/z>`` with ``--lookahead``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from torch import nn

from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models


class PhaseTimer(BaseCallback):
    """Wall time spent collecting rollouts (the rest of ``learn`` is the update), and the sums of a
    Trainer's per-phase ``times``."""

    def __init__(self) -> None:
        super().__init__()
        self.rollout_s = 0.0
        self.phases: dict[str, float] = {}

    def _on_rollout_start(self) -> None:
        self._start = time.perf_counter()

    def _on_rollout_end(self) -> None:
        self.rollout_s += time.perf_counter() - self._start

    def _on_step(self) -> bool:
        for phase, seconds in getattr(self.model, "times", {}).items():
            self.phases[phase] = self.phases.get(phase, 0.0) + seconds
        return True


def shared_kwargs(args: argparse.Namespace) -> dict:
    batch = args.n_envs * args.n_steps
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
    start = time.perf_counter()
    learn(steps, timer)
    total = time.perf_counter() - start
    return steps / total, timer.rollout_s, total - timer.rollout_s, dict(timer.phases)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="mamujoco/HalfCheetah-2x3-v0")
    parser.add_argument("--sb3-env", default="HalfCheetah-v5")
    parser.add_argument("--n-envs", type=int, default=20)
    parser.add_argument("--n-steps", type=int, default=200)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--minibatches", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations per run")
    parser.add_argument("--repeats", type=int, default=3, help="alternating runs of each side")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--lookahead", action="store_true", help="add a lookahead-HAPPO side")
    parser.add_argument("--lookahead-kwargs", type=json.loads, default={}, help="JSON for LookaheadConfig")
    parser.add_argument("--lookahead-warmup", type=int, default=None, help="default: one iteration")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    kwargs = shared_kwargs(args)
    batch = args.n_envs * args.n_steps
    critic = dict(
        net_arch=[128, 128, 128],
        activation="relu",
        learning_rate=5e-4,
        n_epochs=args.epochs,
        batch_size=batch // args.minibatches,
        max_grad_norm=10.0,
    )

    def make_trainer(lookahead: LookaheadConfig | bool) -> Trainer:
        models = agent_models(args.env, seed=0, **kwargs)
        return Trainer(
            args.env,
            models,
            "happo",
            n_envs=args.n_envs,
            seed=0,
            critic_kwargs=critic,
            verbose=0,
            lookahead=lookahead,
        )

    trainer = make_trainer(False)
    ppo = PPO(
        "MlpPolicy", make_vec_env(args.sb3_env, n_envs=args.n_envs, seed=0), seed=0, device="cpu", **kwargs
    )
    sides = {
        "happo": lambda steps, cb: trainer.learn(steps, callback=cb),
        "ppo": lambda steps, cb: ppo.learn(steps, callback=cb, reset_num_timesteps=False),
    }
    untimed = {"happo": 1, "ppo": 1}
    if args.lookahead:
        warmup = math.ceil((args.lookahead_warmup or batch) / batch)  # iterations
        lookahead = make_trainer(LookaheadConfig(**{"warmup_steps": warmup * batch, **args.lookahead_kwargs}))
        sides["lookahead"] = lambda steps, cb: lookahead.learn(steps, callback=cb)
        untimed["lookahead"] = warmup + 1  # plain warm-up, then the iteration with the first (full) fit
    timer = PhaseTimer()
    for name, learn in sides.items():  # warm-up iterations, not timed
        learn(untimed[name] * batch, timer)
    results: dict[str, list[tuple[float, float, float, dict[str, float]]]] = {name: [] for name in sides}
    for _ in range(args.repeats):
        for name, learn in sides.items():
            results[name].append(time_learn(learn, args.iterations * batch, timer))

    print(
        f"{args.env} HAPPO ({len(trainer.models)} agents) vs SB3 PPO on {args.sb3_env}: {args.n_envs} envs x "
        f"{args.n_steps} steps, {args.epochs} epochs, {args.minibatches} minibatch(es), {args.threads} thread(s)"
    )
    print(f"{'':9} {'steps/s':>9} {'rollout s/it':>13} {'update s/it':>12}")
    median = {}
    for name, runs in results.items():
        median[name] = statistics.median(r[0] for r in runs)
        rollout = statistics.median(r[1] for r in runs) / args.iterations
        update = statistics.median(r[2] for r in runs) / args.iterations
        print(f"{name:9} {median[name]:9.0f} {rollout:13.3f} {update:12.3f}")
    trainer.close()
    line = f"happo_sps={median['happo']:.0f} ppo_sps={median['ppo']:.0f} ratio={median['happo'] / median['ppo']:.3f}"
    if args.lookahead:
        lookahead.close()
        phases = list(results["lookahead"][0][3])
        split = {
            p: statistics.median(r[3][p] for r in results["lookahead"]) / args.iterations for p in phases
        }
        total = sum(split.values())
        print(
            "lookahead-HAPPO seconds per iteration: "
            + ", ".join(f"{p} {s:.3f} ({s / total:.0%})" for p, s in split.items())
        )
        overhead = median["happo"] / median["lookahead"]
        print(f"lookahead-HAPPO wall time per real step: {overhead:.2f}x HAPPO's (target <= 2x)")
        line += f" lookahead_sps={median['lookahead']:.0f} overhead={overhead:.3f}"
    print(line)


if __name__ == "__main__":
    main()
