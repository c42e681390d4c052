"""Twin refit cost against model quality on HalfCheetah 2x3 (issue 17 item 4), side by side in one process.

    python benchmarks/twin_fit_cost.py                        # 10 iterations x 2 model seeds, ~4 CPU minutes
    python benchmarks/twin_fit_cost.py --random-share 1.0     # warm-up on random actions only: the refits must adapt
    python benchmarks/twin_fit_cost.py --iterations 3 --seeds 1 --variants "40x256 (default)" 20x512
    python benchmarks/twin_fit_cost.py --seeds 0              # only the AdamW step per optimizer_impl (seconds)

The data: the shipped HAPPO policy (``marl_lookahead/pretrained/halfcheetah-2x3-happo``) with its
stochastic actions in ``--envs`` copies (one seed); in the first ``--buffer`` rows (the warm-up) a
``--random-share`` of the episodes act uniformly at random instead (early-training-like data), then
``--iterations`` chunks of ``--rows`` policy rows (one HAPPO iteration of the preset each; the random
episodes switch to the policy there, as a trainer's do when its policy changes). Four more
copies, never fitted on, give the fixed held-out set (``--holdout`` rows spread over the whole run).

Each variant is a :class:`~marl_lookahead.algos.twin.LearnedTwin` (the trainer's twin, its own
``fit()``: the ensemble, its normalizer refits, the holdout split, early stopping) built from the
HalfCheetah preset's :class:`~marl_lookahead.algos.LookaheadConfig` with the variant's overrides. The
refit schedule is the trainer's: the first fit on the warm-up buffer (until early stopping, at most
``first_fit_epochs``), then per iteration ``--rows`` new rows and one incremental fit (``fit_steps`` x
``fit_batch_size``). Variants that differ only in the incremental fit start from a copy of the
default's first fit (so they differ in nothing else); variants with another model (members, optimizer)
run their own first fit. In every iteration the variants fit in turn (the order rotates); the CPU time
(``time.process_time``, one torch thread) of each incremental fit is a sample, the median and best are
over iterations and seeds; "cost/it" counts the fits per iteration ("every 2nd": half the iterations
refit; "no refit": the first fit's model all along, the control that shows how much the refits
matter at all). Quality after each iteration, on the held-out set, the elites' mean
prediction (``sample=False``): the MSE of Delta s per state dim in units of that dim's held-out variance,
averaged over dims (1.0: no better than the mean), and the reward R^2; "lib" is the fit's own
``model_state_mse`` (its in-buffer holdout split, the trainer's ``lookahead/model_state_mse``). Quality
columns are means over iterations ("last it": the last iteration's Delta s MSE); ``d`` columns are the
paired difference to the default per seed.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th

from marl_lookahead import pretrained
from marl_lookahead.algos import LookaheadConfig
from marl_lookahead.algos.twin import LearnedTwin
from marl_lookahead.envs.vector import make_vec
from marl_lookahead.model import ReplayBuffer
from marl_lookahead.model.buffer import Transitions
from marl_lookahead.model.dynamics import OPTIMIZER_IMPLS

ENV = "mamujoco/HalfCheetah-2x3-v0"
SHIPPED = "halfcheetah-2x3-happo"
HOLDOUT_ENVS = 4
FIT_SHARE = (0.29, 0.34)  # the refit's share of a lookahead iteration (benchmarks/RESULTS.md, issue 17 items 3-4)


@dataclass
class Variant:
    """A name, its :class:`LookaheadConfig` overrides and ``model_kwargs`` entries (merged into the
    preset's); it refits in every ``every``-th iteration (0: never, the control); ``own_first_fit``: it
    needs its own first fit (another model or optimizer)."""

    name: str
    overrides: dict[str, Any] = field(default_factory=dict)
    model: dict[str, Any] = field(default_factory=dict)
    every: int = 1

    @property
    def own_first_fit(self) -> bool:
        return bool(self.model)


VARIANTS = [
    Variant("40x256 (default)"),
    Variant("20x512", {"fit_steps": 20, "fit_batch_size": 512}),
    Variant("10x1024", {"fit_steps": 10, "fit_batch_size": 1024}),
    Variant("20x256", {"fit_steps": 20}),
    Variant("40x256 foreach", model={"optimizer_impl": "foreach"}),
    Variant("40x256 fused", model={"optimizer_impl": "fused"}),
    Variant("members 3/2", model={"members": 3, "elites": 2}),
    Variant("40x256 every 2nd", every=2),
    Variant("no refit (control)", every=0),
]
DEFAULT = VARIANTS[0].name


def collect(args: argparse.Namespace) -> tuple[ReplayBuffer, ReplayBuffer]:
    """``(stream, holdout)``: the fitted rows in arrival order (warm-up buffer, then the iterations'
    chunks; time-major over copies, as the trainer adds them) and the held-out rows."""
    models, _ = pretrained.load(SHIPPED)
    n = args.envs + HOLDOUT_ENVS
    vec = make_vec(ENV, n, seed=args.data_seed)
    agents = vec.possible_agents
    spaces = {agent: vec.action_space(agent) for agent in agents}
    warmup_steps = args.buffer // args.envs
    steps = warmup_steps + args.iterations * (args.rows // args.envs)
    stream = ReplayBuffer.for_env(vec, steps * args.envs)
    holdout_all = ReplayBuffer.for_env(vec, steps * HOLDOUT_ENVS)
    rng = np.random.default_rng(args.data_seed)
    th.manual_seed(args.data_seed)  # the policies' action noise
    obs, info = vec.reset(seed=args.data_seed)
    state = info["state"]
    fitted = np.arange(n) < args.envs
    random_episode = (rng.random(n) < args.random_share) & fitted
    for t in range(steps):
        actions = {agent: model.predict(obs[agent], deterministic=False)[0] for agent, model in models.items()}
        for agent, space in spaces.items():
            rows = np.flatnonzero(random_episode)
            actions[agent][rows] = rng.uniform(space.low, space.high, (len(rows), *space.shape))
        next_obs, reward, terminated, truncated, info = vec.step(actions)
        for buffer, rows in ((stream, fitted), (holdout_all, ~fitted)):
            buffer.add_batch(
                state[rows],
                {agent: obs[agent][rows] for agent in agents},
                {agent: actions[agent][rows] for agent in agents},
                reward[rows],
                info["final_state"][rows],
                {agent: info["final_obs"][agent][rows] for agent in agents},
                terminated[rows],
                truncated[rows],
            )
        restart = info["done"] & fitted  # each new warm-up episode of a fitted copy draws random or policy
        random_episode[restart] = rng.random(int(restart.sum())) < args.random_share
        if t + 1 == warmup_steps:  # from the first iteration on only the policy acts (mid-episode too)
            random_episode[:] = False
        obs, state = next_obs, info["state"]
    vec.close()
    holdout = ReplayBuffer.for_env(vec, args.holdout)
    picked = np.sort(rng.choice(len(holdout_all), size=min(args.holdout, len(holdout_all)), replace=False))
    holdout.add_batch(*_fields(holdout_all.get(picked)))
    return stream, holdout


def _fields(data: Transitions) -> list[Any]:
    """A :class:`Transitions` as the positional arguments of :meth:`ReplayBuffer.add_batch`."""
    return [getattr(data, f.name) for f in dataclasses.fields(data)]


def quality(twin: LearnedTwin, holdout: Transitions) -> tuple[float, float]:
    """``(Delta s MSE in units of each dim's held-out variance, averaged over dims; reward R^2)`` of the
    elites' mean prediction on the held-out rows."""
    next_states, rewards, _ = twin.dynamics.predict(holdout.state, holdout.actions, sample=False)
    delta = holdout.next_state - holdout.state
    nmse = float(np.mean(((next_states - holdout.next_state) ** 2).mean(0) / delta.var(0).clip(1e-12)))
    r2 = 1.0 - float(((rewards - holdout.reward) ** 2).sum() / ((holdout.reward - holdout.reward.mean()) ** 2).sum())
    return nmse, r2


def build(variant: Variant, seed: int) -> LearnedTwin:
    base = LookaheadConfig.for_env(ENV).twin  # the twin's TwinConfig
    config = dataclasses.replace(base, **{**variant.overrides, "model_kwargs": {**base.model_kwargs, **variant.model}})
    return LearnedTwin(ENV, {}, seed, config.model_rollouts, config)


def run_seed(seed: int, variants: list[Variant], stream: ReplayBuffer, holdout: Transitions, args: argparse.Namespace):
    """One model seed: every variant's first fit (or the default's copy) and ``--iterations`` refits."""
    twins = {v.name: build(v, seed) for v in variants}
    warmup = stream.get(np.arange(args.buffer))
    for twin in twins.values():
        twin.buffer.add_batch(*_fields(warmup))
    first_fit = {}
    shared_state = None
    for v in variants:
        if v.own_first_fit or shared_state is None:
            started = time.process_time()
            twins[v.name].fit()
            first_fit[v.name] = time.process_time() - started
            if not v.own_first_fit:
                shared_state = twins[v.name].state_dict()
        else:  # a deep copy: optimizer.load_state_dict keeps the given tensors
            twins[v.name].load_state_dict(copy.deepcopy(shared_state))
    if DEFAULT in twins and "40x256 foreach" in twins:
        identical = [_same_weights(twins[DEFAULT], twins["40x256 foreach"])]
    else:
        identical = []
    rows = {v.name: {"seconds": [], "nmse": [], "r2": [], "lib": []} for v in variants}
    for it in range(args.iterations):
        chunk = stream.get(np.arange(args.buffer + it * args.rows, args.buffer + (it + 1) * args.rows))
        shift = it % len(variants)
        for v in variants[shift:] + variants[:shift]:
            twin = twins[v.name]
            twin.buffer.add_batch(*_fields(chunk))
            if v.every and it % v.every == 0:
                started = time.process_time()
                logs = twin.fit()
                rows[v.name]["seconds"].append(time.process_time() - started)
                rows[v.name]["lib"].append(logs["model_state_mse"])
            nmse, r2 = quality(twin, holdout)
            rows[v.name]["nmse"].append(nmse)
            rows[v.name]["r2"].append(r2)
        if identical:
            identical.append(_same_weights(twins[DEFAULT], twins["40x256 foreach"]))
        print(f"  seed {seed} iteration {it + 1}/{args.iterations} done", flush=True)
    return rows, first_fit, identical


def _same_weights(a: LearnedTwin, b: LearnedTwin) -> bool:
    return all(th.equal(p, q) for p, q in zip(a.dynamics.net.parameters(), b.dynamics.net.parameters()))


def adam_step_ms(repeats: int = 7, steps: int = 200) -> dict[str, float]:
    """CPU ms of one ``optimizer.step()`` of the preset's ensemble per ``optimizer_impl`` (None: the
    default), on fixed random gradients: median of ``repeats`` alternating blocks of ``steps``."""
    optimizers = {}
    for impl in OPTIMIZER_IMPLS:
        dynamics = build(Variant(str(impl), model={"optimizer_impl": impl}), 0).dynamics
        for p in dynamics.net.parameters():
            p.grad = th.randn(p.shape, generator=th.Generator().manual_seed(p.numel())) * 1e-3
        optimizers[str(impl)] = dynamics.optimizer
    times: dict[str, list[float]] = {name: [] for name in optimizers}
    for _ in range(repeats):
        for name, optimizer in optimizers.items():
            started = time.process_time()
            for _ in range(steps):
                optimizer.step()
            times[name].append((time.process_time() - started) / steps * 1e3)
    return {name: statistics.median(values) for name, values in times.items()}


def report(results: dict[int, tuple], variants: list[Variant]) -> None:
    """Print the table (see the module docstring)."""

    def pooled(name: str, key: str) -> list[float]:
        return [x for rows, _, _ in results.values() if name in rows for x in rows[name][key]]

    def per_seed(name: str, key: str) -> dict[int, float]:
        return {seed: statistics.fmean(rows[name][key]) for seed, (rows, _, _) in results.items() if name in rows}

    names = [v.name for v in variants]
    base = statistics.median(pooled(DEFAULT, "seconds")) if DEFAULT in names else float("nan")
    print(
        f"{'variant':<19} {'seeds':>5} {'ms/fit med':>10} {'best':>5} {'fits/it':>7} {'cost/it vs dflt':>15} "
        f"{'saves of a la-iter':>18} {'1st fit s':>9} {'dS nMSE':>7} {'d per seed':>15} {'last it':>7} "
        f"{'rew R2':>7} {'d per seed':>15} {'lib':>6}"
    )
    for v in variants:
        seconds = pooled(v.name, "seconds")
        fits = len(seconds) / len(pooled(v.name, "nmse"))
        ratio = statistics.median(seconds) * fits / base if seconds else 0.0
        lo, hi = ((1 - ratio) * share * 100 for share in FIT_SHARE)
        firsts = [ff[v.name] for _, ff, _ in results.values() if v.name in ff]
        cells = []
        for key in ("nmse", "r2"):
            mine, default = per_seed(v.name, key), per_seed(DEFAULT, key) if DEFAULT in names else {}
            deltas = "/".join(f"{mine[seed] - default[seed]:+.4f}" for seed in mine if seed in default)
            cells.append(f"{statistics.fmean(mine.values()):>7.4f} {deltas:>15}")
        last = statistics.fmean(rows[v.name]["nmse"][-1] for rows, _, _ in results.values() if v.name in rows)
        lib = f"{statistics.fmean(pooled(v.name, 'lib')):.4f}" if seconds else "-"
        print(
            f"{v.name:<19} {len(per_seed(v.name, 'nmse')):>5} "
            f"{f'{statistics.median(seconds) * 1e3:.0f}' if seconds else '-':>10} "
            f"{f'{min(seconds) * 1e3:.0f}' if seconds else '-':>5} {fits:>7.1f} {ratio:>15.2f} "
            f"{f'{lo:.0f}% to {hi:.0f}%':>18} {f'{statistics.fmean(firsts):.1f}' if firsts else 'shared':>9} "
            f"{cells[0]} {last:>7.4f} {cells[1]} "
            f"{lib:>6}"
        )
    if DEFAULT in names and len(results) > 1:
        spread = [per_seed(DEFAULT, key).values() for key in ("nmse", "r2")]
        print(
            "noise: the default's mean over iterations per seed: dS nMSE "
            f"{'/'.join(f'{x:.4f}' for x in spread[0])}, reward R2 {'/'.join(f'{x:.4f}' for x in spread[1])}"
        )
    flags = [flag for _, _, identical in results.values() for flag in identical]
    if flags:
        verdict = "YES, bit for bit" if all(flags) else f"NO ({flags.count(False)} of {len(flags)} checks differ)"
        print(f"foreach weights equal to the default's after the first fit and every refit: {verdict}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=10, help="incremental fits after the first")
    parser.add_argument(
        "--seeds", type=int, default=2, help="model seeds 0..seeds-1 (the data is the same); 0: only the AdamW step"
    )
    parser.add_argument("--envs", type=int, default=20, help="fitted env copies")
    parser.add_argument("--buffer", type=int, default=50_000, help="rows at the first fit (the preset's buffer_size)")
    parser.add_argument("--rows", type=int, default=4_000, help="new rows per iteration (20 envs x 200 steps)")
    parser.add_argument("--holdout", type=int, default=5_000, help="held-out rows")
    parser.add_argument("--random-share", type=float, default=0.3, help="random-action episodes in the warm-up")
    parser.add_argument("--data-seed", type=int, default=0)
    parser.add_argument(
        "--optimizer-seeds", type=int, default=1, help="the optimizer_impl variants run in the first this many seeds"
    )
    parser.add_argument(
        "--variants", nargs="+", default=[v.name for v in VARIANTS if v.name != "40x256 fused"],
        choices=[v.name for v in VARIANTS], help="default: all but '40x256 fused' (its own first fit, ~40 s CPU)",
    )  # fmt: skip
    args = parser.parse_args()
    th.set_num_threads(1)
    variants = [v for v in VARIANTS if v.name in args.variants]
    started = time.process_time()
    if args.seeds > 0:
        stream, holdout = collect(args)
        print(f"data: {len(stream)} fitted rows, {len(holdout)} held out ({time.process_time() - started:.0f} s CPU)")
        results = {}
        for seed in range(args.seeds):
            ran = [v for v in variants if seed < args.optimizer_seeds or "optimizer_impl" not in v.model]
            results[seed] = run_seed(seed, ran, stream, holdout.all(), args)
        report(results, variants)
    steps = ", ".join(f"optimizer_impl={impl} {ms:.3f}" for impl, ms in adam_step_ms().items())
    print(f"AdamW step alone of the 5-member 3x128 ensemble, CPU ms (median of 7 x 200 steps): {steps}")
    print(f"total {time.process_time() - started:.0f} s CPU")


if __name__ == "__main__":
    main()
