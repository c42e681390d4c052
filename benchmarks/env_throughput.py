"""Steps per second of MA-MuJoCo envs, measured side by side in one run (random actions).

For HalfCheetah 2x3, Ant 2x4, Walker2d 2x3 and Humanoid 9|8 it times
  raw      ``gymnasium.make("<Robot>-v5")`` (with its standard wrappers), stepped with the joint action,
  unwr.    the same env unwrapped (what our env steps internally),
  ours     ``marl_lookahead.envs.mamujoco.parallel_env(robot, conf)``,
  g-r      Gymnasium-Robotics ``mamujoco_v1.parallel_env(robot, conf)`` (when installed),
in interleaved rounds, reporting each column's best round (the least disturbed by other load),
then the throughput of ``make_vec`` with 2 workers, sync vs async, and (issue 17) a vector step of 20
copies: our default (native) vector env, the same with 2 threads, our sync backend, SB3's
``DummyVecEnv`` over ``<Robot>-v5`` (``make_vec_env``) and a bare loop of ``mj_step(model, data,
frame_skip)`` over the native env's own ``MjData`` (the physics limit). Every round of that section
starts all of them from the same physics states (the native env's snapshot, written into the other
sides' ``MjData``) and steps them with the same actions, so they simulate the same trajectories and
the ratios measure the wrappers only. That section reports env steps per CPU second of this process
(robust to other load on a shared machine; one thread) and per wall second (the 2-thread column).
Actions are drawn up front from one seeded generator; episodes
that end are reset. Targets (issue 2): Ant 2x4 ours >= 0.92x raw and >= 1.3x g-r; HalfCheetah 2x3 ours
>= 0.85x raw and >= 1.2x g-r; (issue 17) native >= 1.1x DummyVecEnv and >= 0.85x the bare loop.

    python benchmarks/env_throughput.py            # ~3 minutes
    python benchmarks/env_throughput.py --quick    # a smoke run
    python benchmarks/env_throughput.py --only-vector20
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings
from collections.abc import Callable

import gymnasium
import numpy as np

from marl_lookahead.envs.mamujoco import parallel_env

CASES = [("HalfCheetah", "2x3", 20000), ("Ant", "2x4", 5000), ("Walker2d", "2x3", 20000), ("Humanoid", "9|8", 3000)]
TARGETS = {("Ant", "2x4"): (0.92, 1.3), ("HalfCheetah", "2x3"): (0.85, 1.2)}
POOL = 1000  # distinct random actions, cycled


def _gymnasium_robotics() -> Callable | None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from gymnasium_robotics import mamujoco_v1
    except ImportError:
        return None
    return mamujoco_v1.parallel_env


def _time_single(env: gymnasium.Env, actions: np.ndarray, steps: int) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for i in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[i % POOL])
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def time_parallel(env, actions: list[dict], steps: int) -> float:
    """Steps/s of a PettingZoo ParallelEnv stepped through ``actions`` (cycled), resetting at episode ends."""
    env.reset(seed=0)
    start = time.perf_counter()
    for i in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[i % POOL])
        if any(terminated.values()) or any(truncated.values()):
            env.reset()
    return steps / (time.perf_counter() - start)


def measure(scenario: str, agent_conf: str, steps: int, rounds: int, upstream: Callable | None) -> dict[str, float]:
    """Best steps/s per column over interleaved rounds."""
    ours = parallel_env(scenario, agent_conf)
    raw = gymnasium.make(f"{scenario}-v5")
    unwrapped = gymnasium.make(f"{scenario}-v5").unwrapped
    rng = np.random.default_rng(0)
    per_agent = [
        {
            a: rng.uniform(ours.action_space(a).low, ours.action_space(a).high).astype(np.float32)
            for a in ours.possible_agents
        }
        for _ in range(POOL)
    ]
    joint = np.zeros((POOL, raw.action_space.shape[0]), np.float32)
    for row, actions in zip(joint, per_agent):
        for agent, action in actions.items():
            row[ours.act_indices(agent)] = action
    columns: dict[str, Callable[[], float]] = {
        "raw": lambda: _time_single(raw, joint, steps),
        "unwr.": lambda: _time_single(unwrapped, joint, steps),
        "ours": lambda: time_parallel(ours, per_agent, steps),
    }
    if upstream is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            theirs = upstream(scenario, agent_conf)
        columns["g-r"] = lambda: time_parallel(theirs, per_agent, steps)
    return best_of(columns, rounds)


def best_of(columns: dict[str, Callable[[], float]], rounds: int) -> dict[str, float]:
    """Each column's best rate over ``rounds`` interleaved rounds (the least disturbed by other load)."""
    samples: dict[str, list[float]] = {name: [] for name in columns}
    for _ in range(rounds):
        for name, run in columns.items():
            samples[name].append(run())
    return {name: max(values) for name, values in samples.items()}


def measure_vector(env_id: str, steps: int, rounds: int) -> dict[str, float]:
    """Env steps/s (2 envs x vector steps / s) of make_vec with 2 workers, per backend."""
    from marl_lookahead.envs.vector import make_vec

    result = {}
    for backend in ("sync", "async"):
        with make_vec(env_id, 2, backend=backend, seed=0) as vec:
            rng = np.random.default_rng(0)
            actions = [
                {
                    a: rng.uniform(-1, 1, (2,) + vec.action_space(a).shape).astype(np.float32)
                    for a in vec.possible_agents
                }
                for _ in range(100)
            ]
            vec.reset()
            rates = []
            for _ in range(rounds):
                start = time.perf_counter()
                for i in range(steps):
                    vec.step(actions[i % 100])
                rates.append(2 * steps / (time.perf_counter() - start))
            result[backend] = max(rates)
    return result


VECTOR20 = [("HalfCheetah", "2x3", 200), ("Ant", "2x4", 80)]  # vector steps per round (< one episode)
BLOCK = 10  # vector steps timed together; a side's time is the sum of each block's best round


def measure_vector20(scenario: str, agent_conf: str, steps: int, rounds: int, n: int = 20) -> dict[str, float]:
    """Env steps/s (n x vector steps / s) of a 20-copy vector step; every round starts every side from the
    same physics states (see the module docstring), and each block of ``BLOCK`` steps counts with its
    fastest round (the one least disturbed by other load)."""
    import mujoco
    from stable_baselines3.common.env_util import make_vec_env

    from marl_lookahead.envs.vector import make_vec

    env_id = f"mamujoco/{scenario}-{agent_conf}-v0"
    native = make_vec(env_id, n, seed=0)
    threaded = make_vec(env_id, n, seed=0, n_threads=2)
    sync = make_vec(env_id, n, backend="sync", seed=0)
    dummy = make_vec_env(f"{scenario}-v5", n_envs=n, seed=0)
    for vec in (native, threaded, sync):
        vec.reset()
    dummy.reset()
    rng = np.random.default_rng(0)
    per_agent = [
        {a: rng.uniform(-1, 1, (n, *native.action_space(a).shape)).astype(np.float32) for a in native.possible_agents}
        for _ in range(steps)
    ]
    order = np.concatenate([native.envs[0].act_indices(a) for a in native.possible_agents])
    joint = [np.empty((n, order.size), np.float32) for _ in range(steps)]
    for rows, actions in zip(joint, per_agent):
        rows[:, order] = np.concatenate([actions[a] for a in native.possible_agents], axis=1)
    start = native.get_env_states()
    model, frame_skip = native.layout.model, native.layout.frame_skip
    integration = mujoco.mjtState.mjSTATE_INTEGRATION

    def restore(datas: list) -> None:
        for data, snapshot in zip(datas, start):
            mujoco.mj_setState(model, data, np.asarray(snapshot["physics"]), integration)
            mujoco.mj_forward(model, data)

    def timed(run: Callable[[int], None], prepare: Callable[[], None]) -> Callable[[], np.ndarray]:
        def once() -> np.ndarray:  # (wall, CPU) seconds of each block of BLOCK vector steps
            prepare()
            seconds = []
            for first in range(0, steps, BLOCK):
                wall, cpu = time.perf_counter(), time.process_time()
                for i in range(first, min(first + BLOCK, steps)):
                    run(i)
                seconds.append((time.perf_counter() - wall, time.process_time() - cpu))
            return np.array(seconds)

        return once

    def bare(i: int) -> None:
        for k, data in enumerate(native._datas):
            data.ctrl[:] = joint[i][k]
            mujoco.mj_step(model, data, nstep=frame_skip)

    dummy_datas = [env.unwrapped.data for env in dummy.envs]
    columns = {
        "native": timed(lambda i: native.step(per_agent[i]), lambda: native.set_env_states(start)),
        "native 2 threads": timed(lambda i: threaded.step(per_agent[i]), lambda: threaded.set_env_states(start)),
        "sync": timed(lambda i: sync.step(per_agent[i]), lambda: sync.set_env_states(start)),
        "DummyVecEnv": timed(lambda i: dummy.step(joint[i]), lambda: restore(dummy_datas)),
        "bare mj_step": timed(bare, lambda: native.set_env_states(start)),
    }
    samples: dict[str, list[np.ndarray]] = {name: [] for name in columns}
    try:
        for _ in range(rounds):  # interleaved; each block's least disturbed round counts
            for name, once in columns.items():
                samples[name].append(once())
        best = {name: np.min(blocks, axis=0).sum(axis=0) for name, blocks in samples.items()}  # (wall, CPU)
        return {
            f"{name} {clock}": n * steps / seconds[k]
            for name, seconds in best.items()
            for k, clock in enumerate(("wall", "cpu"))
        }
    finally:
        for vec in (native, threaded, sync, dummy):
            vec.close()


def print_vector20(rounds: int, scale: float) -> None:
    """The table: env steps/s per CPU second of this process (one thread: robust to other load) and per
    wall second (where a second thread can help), and the ratios on both clocks."""
    print("\nvector step of 20 copies (issue 17): env steps/s, same physics states and actions on every side")
    names = ["native", "sync", "DummyVecEnv", "bare mj_step"]
    print(
        f"{'env':16s}{'clock':>6s}"
        + "".join(f"{name:>14s}" for name in names)
        + f"{'2 threads':>11s}{'nat/Dummy':>11s}{'nat/bare':>10s}  target"
    )
    for scenario, agent_conf, steps in VECTOR20:
        rates = measure_vector20(scenario, agent_conf, max(10, int(steps * scale)), rounds)
        for clock in ("cpu", "wall"):
            rate = {name: rates[f"{name} {clock}"] for name in names}
            threads = f"{rates['native 2 threads wall']:11.0f}" if clock == "wall" else f"{'-':>11s}"
            to_dummy, to_bare = rate["native"] / rate["DummyVecEnv"], rate["native"] / rate["bare mj_step"]
            met = "met" if to_dummy >= 1.1 and to_bare >= 0.85 else "NOT met"
            print(
                f"{scenario + ' ' + agent_conf:16s}{clock:>6s}"
                + "".join(f"{rate[name]:14.0f}" for name in names)
                + f"{threads}{to_dummy:11.2f}{to_bare:10.2f}  >=1.1x Dummy, >=0.85x bare: {met}"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds per env (best reported)")
    parser.add_argument("--scale", type=float, default=1.0, help="multiplies the steps per round")
    parser.add_argument("--quick", action="store_true", help="1 round at 1/20 of the steps")
    parser.add_argument("--only-vector20", action="store_true", help="only the 20-copy vector step section")
    args = parser.parse_args()
    rounds, scale = (1, 0.05) if args.quick else (args.rounds, args.scale)
    if args.only_vector20:
        print_vector20(rounds, scale)
        return
    upstream = _gymnasium_robotics()

    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, python "
        f"{platform.python_version()}, gymnasium {gymnasium.__version__}, mujoco {__import__('mujoco').__version__}"
    )
    print(f"{rounds} interleaved rounds per env, best round; steps/s (higher is better)\n")
    header = f"{'env':22s}{'raw':>9s}{'unwr.':>9s}{'ours':>9s}{'g-r':>9s}{'ours/raw':>10s}{'ours/g-r':>10s}  target"
    print(header)
    print("-" * len(header))
    for scenario, agent_conf, steps in CASES:
        rates = measure(scenario, agent_conf, max(50, int(steps * scale)), rounds, upstream)
        to_raw = rates["ours"] / rates["raw"]
        to_upstream = rates["ours"] / rates["g-r"] if "g-r" in rates else float("nan")
        target = TARGETS.get((scenario, agent_conf))
        verdict = ""
        if target:
            met = to_raw >= target[0] and (np.isnan(to_upstream) or to_upstream >= target[1])
            verdict = f">={target[0]}x raw, >={target[1]}x g-r: {'met' if met else 'NOT met'}"
        print(
            f"{scenario + ' ' + agent_conf:22s}{rates['raw']:9.0f}{rates['unwr.']:9.0f}{rates['ours']:9.0f}"
            f"{rates.get('g-r', float('nan')):9.0f}{to_raw:10.2f}{to_upstream:10.2f}  {verdict}"
        )

    print("\nvectorized, 2 workers: env steps/s (2 x vector steps/s)")
    for env_id, steps in [("mamujoco/HalfCheetah-2x3-v0", 4000), ("mamujoco/Ant-2x4-v0", 1500)]:
        rates = measure_vector(env_id, max(20, int(steps * scale)), rounds)
        print(
            f"{env_id:30s} sync {rates['sync']:8.0f}   async {rates['async']:8.0f}   "
            f"async/sync {rates['async'] / rates['sync']:.2f}"
        )
    print_vector20(rounds, scale)


if __name__ == "__main__":
    main()
