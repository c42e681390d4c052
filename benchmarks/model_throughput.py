"""Throughput and accuracy of the learned-model twin, side by side with the real MA-MuJoCo envs.

For each env: real env steps/s (random actions, one process), the batched twin's steps/s
(``--batch`` trajectories x ``--members`` members), the fit time (per epoch per 10k transitions and
for a whole early-stopped fit on ``--transitions`` random transitions), and the fitted model's
open-loop error on held-out real trajectories: the one-step MSE of Delta s in units of its std
(the test metric) and the k-step MSE of the state in units of the state's std for k = 1, 5, 10.

    python benchmarks/model_throughput.py                      # HalfCheetah 2x3 and Ant 2x4
    python benchmarks/model_throughput.py --transitions 5000 --max-epochs 5 --envs mamujoco/HalfCheetah-2x3-v0
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import marl_lookahead as ml
from marl_lookahead.model import BatchedModelEnv, DynamicsEnsemble, ReplayBuffer


def real_steps_per_second(env_id: str, steps: int) -> float:
    env = ml.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = [
        {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.possible_agents}
        for _ in range(256)
    ]
    started = time.perf_counter()
    for i in range(steps):
        env.step(actions[i % 256])
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - started)


def twin_steps_per_second(env, dyn, buffer, batch: int, calls: int) -> float:
    twin = BatchedModelEnv(env, dyn, buffer, horizon=15, batch_size=batch, start_window=1000, seed=0)
    twin.reset()
    generator = torch.Generator().manual_seed(0)
    actions = {
        a: torch.rand(batch, env.action_space(a).shape[0], generator=generator) * 2 - 1 for a in env.possible_agents
    }
    for _ in range(3):
        twin.step(actions)
    started = time.perf_counter()
    for _ in range(calls):
        twin.step(actions)
    return batch * calls / (time.perf_counter() - started)


def held_out_segments(env, segments: int, length: int, seed: int):
    """Non-overlapping windows of ``length`` steps inside episodes of a fresh random run:
    states (n, length + 1, S) and actions {agent: (length, n, d)}."""
    run = ReplayBuffer.for_env(env, segments * length * 2)
    run.collect(env, steps=segments * length * 2, seed=seed)
    data = run.all()
    done = data.terminated | data.truncated
    starts = [i for i in range(0, len(data) - length, length) if not done[i : i + length - 1].any()][:segments]
    states = np.stack(
        [np.concatenate([data.state[i : i + length], data.next_state[i + length - 1][None]]) for i in starts]
    )
    actions = {a: np.stack([data.actions[a][i : i + length] for i in starts], axis=1) for a in env.possible_agents}
    return states, actions


def open_loop_errors(dyn, buffer, states, actions, length: int) -> tuple[float, dict[int, float]]:
    data = buffer.all()
    delta_std = (data.next_state - data.state).std(0) + 1e-8
    state_std = data.state.std(0) + 1e-8
    predicted = states[:, 0]
    errors = {}
    for k in range(length):
        step_actions = {a: v[k] for a, v in actions.items()}
        if k == 0:
            one_step, _, _ = dyn.predict(states[:, 0], step_actions, sample=False)
            delta_mse = float(np.mean(((one_step - states[:, 1]) / delta_std) ** 2))
        predicted, _, _ = dyn.predict(predicted, step_actions, sample=False)
        if k + 1 in (1, 5, 10):
            errors[k + 1] = float(np.mean(((predicted - states[:, k + 1]) / state_std) ** 2))
    return delta_mse, errors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["mamujoco/HalfCheetah-2x3-v0", "mamujoco/Ant-2x4-v0"])
    parser.add_argument("--members", type=int, default=7)
    parser.add_argument("--elites", type=int, default=5)
    parser.add_argument("--hidden", default="200,200,200,200")
    parser.add_argument("--batch", type=int, default=400)
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--max-epochs", type=int, default=40)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    hidden = tuple(int(h) for h in args.hidden.split(","))
    print(
        f"torch threads {args.threads}; ensemble {args.members} members ({args.elites} elites), "
        f"hidden {hidden}, "
        f"batch {args.batch}; {args.transitions} random transitions; fit capped at {args.max_epochs} epochs"
    )
    rows = []
    for env_id in args.envs:
        env = ml.make(env_id)
        real = real_steps_per_second(env_id, 5000)
        buffer = ReplayBuffer.for_env(env, args.transitions)
        buffer.collect(env, steps=args.transitions, seed=0)
        dyn = DynamicsEnsemble.for_env(env, members=args.members, elites=args.elites, hidden=hidden, seed=0)
        report = dyn.fit(buffer, max_epochs=args.max_epochs)
        per_epoch_10k = report.seconds / report.epochs / (args.transitions / 10_000)
        twin = twin_steps_per_second(env, dyn, buffer, args.batch, calls=60)
        states, actions = held_out_segments(env, segments=200, length=10, seed=123)
        delta_mse, errors = open_loop_errors(dyn, buffer, states, actions, 10)
        rows.append((env_id, real, twin, per_epoch_10k, report, delta_mse, errors))
        print(
            f"{env_id}: real {real:,.0f} steps/s, twin {twin:,.0f} steps/s ({twin / real:.1f}x); "
            f"fit {report.seconds:.1f} s ({report.epochs} epochs"
            f"{', early-stopped' if report.stopped_early else ''}, {per_epoch_10k:.2f} s/epoch/10k); "
            f"holdout dS MSE {report.state_mse:.3f}, reward R2 {report.reward_r2:.3f}",
            flush=True,
        )
    print(
        f"\n| env | real steps/s | twin steps/s (B={args.batch:d}) | twin / real | fit s/epoch/10k "
        "| fit total s (epochs) | one-step dS MSE | state MSE k=1 / 5 / 10 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for env_id, real, twin, per_epoch, report, delta_mse, errors in rows:
        print(
            f"| {env_id} | {real:,.0f} | {twin:,.0f} | {twin / real:.1f}x | {per_epoch:.2f} "
            f"| {report.seconds:.1f} ({report.epochs}) "
            f"| {delta_mse:.3f} | {errors[1]:.3f} / {errors[5]:.3f} / {errors[10]:.3f} |"
        )


if __name__ == "__main__":
    main()
