"""Where one update's time goes, per phase, against SB3 PPO's ``train()`` on a batch of the same size.

One process, one torch thread. The Trainer collects one real batch with the task's preset (default:
HalfCheetah 2x3, grl2: 20 envs x 200 steps, 5 epochs x 40 minibatches of 100); then, alternating with
SB3 PPO's ``train()`` on a rollout buffer of the same size, shapes and settings (HalfCheetah-v5), each
repeat runs ``update_in_place`` on fresh copies of the agents and the critic and splits its wall time
into the actors' minibatch epochs, the critic's fit and the rest (log-probs of pi^k, V(s), V-trace, the
post-update pass). Times are CPU seconds of this process (``time.process_time``, one thread), so they
hold under other load on the machine; each side's median over ``--repeats`` is printed with its ratio
to SB3's ``train()``.

    python benchmarks/update_profile.py                       # the working tree
    python benchmarks/update_profile.py /tmp/snapshot         # a `git archive` snapshot of another commit
    python benchmarks/update_profile.py --env mamujoco/Walker2d-2x3-v0 --sb3-env Walker2d-v5 --regime grl2 --algo mappo
    python benchmarks/update_profile.py --adam loop --sb3-distributions   # levers off, one at a time
    python benchmarks/update_profile.py --algo mappo --no-stack             # MAPPO's agents one by one

``--no-stack`` trains MAPPO's agents one after another instead of as one stacked network.
``--adam`` switches the actors' and the critic's Adam to another implementation (``fused`` is the
default since the update-speed change, ``loop`` the one before); ``--sb3-distributions`` evaluates the
actors' log-probs through SB3's distribution objects instead of the lean Gaussian path.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any


def timing(times: dict[str, float], key: str, fn: Callable) -> Callable:
    """``fn`` that adds its CPU time to ``times[key]``."""

    def timed(*args: Any, **kwargs: Any) -> Any:
        start = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            times[key] = times.get(key, 0.0) + time.process_time() - start

    return timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("code_dir", nargs="?", help="import marl_lookahead from here (default: installed)")
    parser.add_argument("--env", default="mamujoco/HalfCheetah-2x3-v0")
    parser.add_argument("--sb3-env", default="HalfCheetah-v5")
    parser.add_argument("--algo", default="happo", choices=("happo", "mappo"))
    parser.add_argument("--regime", help="the preset's regime ('grl2', 'harl'); default: the task's own")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--adam", choices=("fused", "foreach", "loop"), help="default: the code's own")
    parser.add_argument("--sb3-distributions", action="store_true", help="log-probs via SB3's distributions")
    parser.add_argument("--no-stack", action="store_true", help="MAPPO: train the agents one by one")
    args = parser.parse_args()
    if args.code_dir:
        sys.path.insert(0, args.code_dir)
    import numpy as np
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import Logger

    th.set_num_threads(1)
    import marl_lookahead
    from marl_lookahead.algos import Trainer, agent_models, clone_models, presets, update
    from marl_lookahead.algos import critic as critic_module

    print("code:", marl_lookahead.__file__, file=sys.stderr)
    if args.sb3_distributions:
        from marl_lookahead.algos.policies import action_distribution

        def sb3_log_prob_and_entropy(model, obs, actions, mask=None):
            dist = action_distribution(model, obs, mask)
            log_prob = dist.log_prob(actions)
            return log_prob, dist.entropy().mean()

        update.log_prob_and_entropy = sb3_log_prob_and_entropy
    cfg = presets(args.env, args.algo, regime=args.regime)
    trainer = Trainer(args.env, agent_models(args.env, seed=0, **cfg["ppo"]), seed=0, verbose=0, **cfg["trainer"])
    trainer._set_progress(10**6)
    batch, _, _ = trainer.collector.collect(trainer.models, trainer.n_steps)
    times: dict[str, float] = {}
    for name in ("_train_actor", "train_actor", "train_stacked_actors"):  # the actors' minibatch epochs
        if hasattr(update, name):
            setattr(update, name, timing(times, "actors", getattr(update, name)))
    critic_module.CentralCritic.fit = timing(times, "critic fit", critic_module.CentralCritic.fit)

    config = trainer.on_policy_config
    if args.no_stack:
        config = dataclasses.replace(config, stack_agents=False)
    n_envs = cfg["trainer"]["n_envs"]
    ppo = PPO("MlpPolicy", make_vec_env(args.sb3_env, n_envs=n_envs, seed=0), seed=0, device="cpu", **cfg["ppo"])
    ppo.set_logger(Logger(None, []))
    ppo._current_progress_remaining = 1.0
    buffer, rng = ppo.rollout_buffer, np.random.default_rng(0)
    for name in ("observations", "actions", "advantages", "returns", "values"):
        array = getattr(buffer, name)
        array[:] = rng.normal(size=array.shape).astype(array.dtype)
    buffer.log_probs[:] = -5.0 + rng.normal(size=buffer.log_probs.shape)
    buffer.full, buffer.pos = True, buffer.buffer_size

    rows: dict[str, list[float]] = {"sb3 train()": [], "ours total": []}
    for repeat in range(args.repeats + 1):  # the first round warms up, not counted
        start = time.process_time()
        ppo.train()
        sb3 = time.process_time() - start
        models, critic = clone_models(trainer.models), copy.deepcopy(trainer.critic)
        if args.adam:
            for optimizer in [m.policy.optimizer for m in models.values()] + [critic.optimizer]:
                for group in optimizer.param_groups:
                    group.update(fused=args.adam == "fused", foreach=args.adam == "foreach")
        times.clear()
        start = time.process_time()
        update.update_in_place(models, critic, batch, config, np.random.default_rng(repeat))
        total = time.process_time() - start
        if repeat == 0:
            continue
        rows["sb3 train()"].append(sb3)
        rows["ours total"].append(total)
        for key in ("actors", "critic fit"):
            rows.setdefault(key, []).append(times.get(key, 0.0))
        rows.setdefault("rest", []).append(total - sum(times.values()))
    median = {key: statistics.median(values) for key, values in rows.items()}
    print(f"{args.env} {args.algo} vs SB3 PPO on {args.sb3_env}, median of {args.repeats}, one thread")
    print(f"{'phase':14s} {'CPU ms':>8s} {'vs sb3':>7s}")
    for key, value in median.items():
        print(f"{key:14s} {value * 1e3:8.1f} {value / median['sb3 train()']:7.2f}")
    trainer.close()
    ppo.env.close()


if __name__ == "__main__":
    main()
