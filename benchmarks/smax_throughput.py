"""SMAX env throughput: our wrappers against jaxmarl's env used directly, measured side by side.

(a) jaxmarl ``HeuristicEnemySMAX``: one jitted ``step`` (its own auto-reset) + ``get_avail_actions``
    per Python loop iteration, results kept on the device;
(b) our ``SMAXEnv`` (PettingZoo ParallelEnv: numpy obs/state/masks, action and mask checks);
(c) jaxmarl vmapped over ``n`` copies: one jitted ``vmap(step)`` + ``vmap(get_avail_actions)`` per
    iteration;
(d) our native vector env ``make_vec("smax/<map>-v0", n)``.
Every env plays "stop" for every ally (always allowed), so all four run the same battles. Compile time
is excluded (two warm-up steps each). Run: ``python benchmarks/smax_throughput.py [--map 3m]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

import marl_lookahead as ml
from marl_lookahead.envs.smax.core import import_jax, smax_core


def rate(step: Callable[[], None], copies: int, seconds: float) -> float:
    """Env steps per second (``copies`` per call) of ``step`` called for about ``seconds``."""
    for _ in range(2):  # compile; jaxmarl's reset state has weakly typed leaves, so step 2 compiles again
        step()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        calls += 1
    return calls * copies / (time.perf_counter() - start)


def jaxmarl_direct(map_name: str, n_envs: int | None) -> Callable[[], None]:
    """A step closure for jaxmarl's env alone (``n_envs`` None: one copy, else vmapped copies)."""
    jax, jnp, _, _ = import_jax()
    env = smax_core(map_name).env  # the same jaxmarl env object our wrappers use
    stop = {agent: jnp.int32(4) for agent in env.agents}

    def one(key, state):
        key, step_key = jax.random.split(key)
        _, state, reward, dones, _ = env.step(step_key, state, stop)
        return key, state, env.get_avail_actions(state), reward, dones

    keys = jax.random.split(jax.random.PRNGKey(0), n_envs or 1)
    states = jax.vmap(env.reset)(keys)[1]
    if n_envs is None:
        keys, states = keys[0], jax.tree.map(lambda leaf: leaf[0], states)
    fn = jax.jit(one if n_envs is None else jax.vmap(one))
    carry = [keys, states]

    def step() -> None:
        key, state, *out = fn(*carry)
        jax.block_until_ready(out)
        carry[:] = [key, state]

    return step


def ours_single(map_name: str) -> Callable[[], None]:
    env = ml.make(f"smax/{map_name}-v0")
    env.reset(seed=0)
    stop = {agent: 4 for agent in env.possible_agents}

    def step() -> None:
        _, _, terminated, truncated, _ = env.step(stop)
        if terminated["agent_0"] or truncated["agent_0"]:
            env.reset()

    return step


def ours_vector(map_name: str, n_envs: int) -> Callable[[], None]:
    vec = ml.make_vec(f"smax/{map_name}-v0", n_envs, seed=0)
    vec.reset()
    stop = {agent: np.full(n_envs, 4) for agent in vec.possible_agents}
    return lambda: vec.step(stop)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="3m", help="SMAX map (default 3m)")
    parser.add_argument("--n-envs", type=int, default=64, help="copies in the vector runs (default 64)")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per run (default 3)")
    args = parser.parse_args()
    n = args.n_envs
    rows = [
        ("(a) jaxmarl, jitted single step", rate(jaxmarl_direct(args.map, None), 1, args.seconds)),
        ("(b) ours, SMAXEnv (ParallelEnv)", rate(ours_single(args.map), 1, args.seconds)),
        (f"(c) jaxmarl, vmapped x{n}", rate(jaxmarl_direct(args.map, n), n, args.seconds)),
        (f"(d) ours, make_vec native x{n}", rate(ours_vector(args.map, n), n, args.seconds)),
    ]
    print(f"SMAX {args.map}, env steps/s ({args.seconds:g} s each, compile excluded)")
    for name, value in rows:
        print(f"  {name:<36} {value:>10.0f}")
    (_, a), (_, b), (_, c), (_, d) = rows
    print(
        f"  ratio ours/direct, single: {b / a:.2f}   vector x{n}: {d / c:.2f}   "
        f"native vector / our single env: {d / b:.1f}x"
    )


if __name__ == "__main__":
    main()
