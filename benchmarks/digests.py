"""Bit-identity digests of short fixed-seed training runs, for refactors that must not change results.

Each case trains a few iterations from a fixed seed and prints SHA-256 prefixes of the policy weights,
the policy optimizers, the centralized critic (weights, optimizer and value-norm statistics), the
lookahead's twin (dynamics ensemble, twin RNG, replay buffer) and an evaluation's returns. Run it
before and after a change and compare the lines:

    .venv/bin/python benchmarks/digests.py                 # the working tree
    .venv/bin/python benchmarks/digests.py /tmp/snapshot   # a `git archive` snapshot of another commit
    .venv/bin/python benchmarks/digests.py --cases happo,oracle
    .venv/bin/python benchmarks/digests.py --check          # against benchmarks/results/digests.txt
    .venv/bin/python benchmarks/digests.py --write          # regenerate that file (results changed on purpose)

``benchmarks/results/digests.txt`` holds the digests of the current code; a change that must not alter
results passes ``--check`` (exit status 1 and the differing lines otherwise).
Single-threaded torch, so the numbers do not depend on the machine's load.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from pathlib import Path
from typing import Any

EXPECTED = Path(__file__).resolve().parent / "results" / "digests.txt"
CASES = ("ippo", "mappo", "happo", "learned", "levers", "oracle", "resume", "masked")
ENV = "mamujoco/HalfCheetah-2x3-v0"
MASKED_ENV = "toy/MaskedLanes-v0"
LOOKAHEAD = {
    "learned": dict(
        warmup_steps=400, model_rollouts=32, model_horizon=5, fit_steps=5, first_fit_epochs=2,
        model_kwargs={"members": 2, "elites": 1, "hidden": [32]}, diagnostic_every=2,
    ),
    "levers": dict(
        warmup_steps=400, model_rollouts=32, model_horizon=5, fit_steps=5, first_fit_epochs=2,
        model_kwargs={"members": 2, "elites": 1, "hidden": [32]}, lookahead_rollouts=0.5, lookahead_epochs=1,
        lookahead_learning_rate=1e-3, lookahead_clip_range=0.3, lookahead_ensemble=2, lookahead_scale="auto",
        shared_order=True, first_agent="start", lookahead_critic="copy", clip_around="behaviour", is_clip=2.0,
    ),
    "oracle": dict(model="oracle", warmup_steps=400, model_rollouts=4, model_horizon=5),
}  # fmt: skip


def _hash(value: Any, h: Any) -> None:
    """Feed a nested structure of tensors, arrays, dicts, lists and scalars into ``h`` (keys sorted)."""
    import numpy as np
    import torch as th

    if isinstance(value, th.Tensor):
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    elif isinstance(value, np.ndarray):
        h.update(np.ascontiguousarray(value).tobytes())
    elif isinstance(value, dict):
        for key in sorted(value, key=str):
            h.update(str(key).encode())
            _hash(value[key], h)
    elif isinstance(value, (list, tuple)):
        for item in value:
            _hash(item, h)
    else:
        h.update(repr(value).encode())


def digest(*values: Any) -> str:
    h = hashlib.sha256()
    for value in values:
        _hash(value, h)
    return h.hexdigest()[:16]


def parts(trainer: Any) -> dict[str, str]:
    """The digests of one trained trainer, by part."""
    import torch as th

    out = {
        "policies": digest({a: m.policy.state_dict() for a, m in trainer.models.items()}),
        "optimizers": digest({a: m.policy.optimizer.state_dict() for a, m in trainer.models.items()}),
    }
    if trainer.critic is not None:  # weights and value-norm statistics (module buffers), optimizer
        out["critic"] = digest(trainer.critic.state_dict(), trainer.critic.optimizer.state_dict())
    look = getattr(trainer, "forecast", None) or getattr(trainer, "lookahead", None)  # from / before issue 25
    twin = getattr(look, "twin", None)
    learned = hasattr(twin, "model_env")  # a LearnedTwin (issue 15)
    owner = twin if learned else look  # before issue 15 the Lookahead held its parts
    if getattr(owner, "dynamics", None) is not None:
        model_env = owner.model_env if learned else owner.twin
        out["twin"] = digest(owner.dynamics.state_dict(), model_env.generator.get_state())
        data = owner.buffer.all()
        out["buffer"] = digest(data.state, data.obs, data.actions, data.reward, data.next_state)
    logs = trainer.lookahead_logs
    if logs:
        out["lookahead_logs"] = digest({k: round(float(v), 12) for k, v in logs.items() if "time" not in k})
        out["log_keys"] = digest(list(logs), list(trainer.times))  # in the order they were written
    out["rng"] = digest(th.get_rng_state(), trainer.rng.bit_generator.state)
    result = trainer.evaluate(n_episodes=2, seed=11)
    out["evaluation"] = digest(result["returns"], result["lengths"])
    return out


def run(case: str) -> dict[str, str]:
    from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models, presets

    if case == "masked":
        models = agent_models(MASKED_ENV, seed=3, n_steps=32, batch_size=64, n_epochs=2)
        trainer = Trainer(MASKED_ENV, models, "happo", n_envs=2, seed=3, verbose=0)
        trainer.learn(256)
    else:
        algo = case if case in ("ippo", "mappo", "happo") else "happo"
        cfg = presets(ENV, algo)
        cfg["ppo"].update(n_steps=50, batch_size=200, n_epochs=2)
        cfg["trainer"].update(n_envs=4)
        if "critic_kwargs" in cfg["trainer"]:
            cfg["trainer"]["critic_kwargs"].update(n_epochs=2, batch_size=200)
        settings = LOOKAHEAD["learned" if case == "resume" else case] if case in (*LOOKAHEAD, "resume") else None
        # flat settings: from_dict from issue 25 on (nested config groups), the constructor before
        build = getattr(LookaheadConfig, "from_dict", None) or (lambda flat: LookaheadConfig(**flat))
        lookahead = build(settings) if settings else False
        trainer = Trainer(
            ENV, agent_models(ENV, seed=3, **cfg["ppo"]), seed=3, verbose=0, lookahead=lookahead, **cfg["trainer"]
        )
        if case == "resume":  # save mid-run, load, go on: the checkpoint's files and the resumed run
            trainer.learn(600)
            with tempfile.TemporaryDirectory() as folder:
                trainer.save(Path(folder) / "checkpoint")
                trainer.close()
                files = sorted(p.name for p in (Path(folder) / "checkpoint").iterdir())
                print(f"{case:8s} {'files':15s} {' '.join(files)}", flush=True)
                trainer = Trainer.load(Path(folder) / "checkpoint")
        trainer.learn(1000 if settings else 400)
    try:
        return parts(trainer)
    finally:
        trainer.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("code_dir", nargs="?", help="import marl_lookahead from here (default: installed)")
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {CASES}")
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--check", action="store_true", help=f"compare with {EXPECTED.name}; exit 1 if any differ")
    what.add_argument("--write", action="store_true", help=f"write the lines to {EXPECTED.name}")
    args = parser.parse_args()
    if args.code_dir:
        sys.path.insert(0, args.code_dir)
    import torch as th

    th.set_num_threads(1)
    import marl_lookahead

    print("code:", marl_lookahead.__file__, file=sys.stderr)
    lines = []
    for case in args.cases.split(","):
        if case not in CASES:
            raise SystemExit(f"--cases: {case!r} is not one of {CASES}")
        for name, value in run(case).items():
            lines.append(f"{case:8s} {name:15s} {value}")
            print(lines[-1], flush=True)
    if args.write:
        EXPECTED.write_text("".join(line + "\n" for line in lines))
    if args.check:
        expected = {tuple(line.split()[:2]): line for line in EXPECTED.read_text().splitlines() if line.strip()}
        differ = [line for line in lines if expected.get(tuple(line.split()[:2])) != line]
        for line in differ:
            print(f"differs: {line}  (expected: {expected.get(tuple(line.split()[:2]), 'no such line')})")
        if differ:
            raise SystemExit(1)
        print(f"all {len(lines)} lines equal {EXPECTED}")


if __name__ == "__main__":
    main()
