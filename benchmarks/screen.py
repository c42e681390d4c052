"""Per-task preset screen: plain HAPPO on each suite task under the candidate settings, to pick each
task's default regime (``marl_lookahead/configs/mamujoco.yaml``) before the suite's 1M-step runs.

    nohup .venv/bin/python benchmarks/screen.py --commit <c> > benchmarks/out/screen.log 2>&1 &   # 300k x 2 seeds
    .venv/bin/python benchmarks/screen.py --summarize-only

Candidates (``CANDIDATES``): HARL's tuned values (``harl``) and the lookahead authors' regime (``grl2``: 5
epochs x 40 minibatches of 100 rows, clip 0.2), each without and with VecNormalize-style observation
normalization plus return-based reward scaling (``-norm``: ``normalize_observations`` and
``normalize_reward``, clip 10); on Walker2d 2x3, whose HARL values use a learning rate of 1e-3, also grl2
with HARL's default 5e-4 for actors and critic (``-lr5e-4``), since 1e-3 with 40 minibatch steps per epoch
is 2x the step size of the other tasks' grl2 runs. Each run: the study's protocol (``lookahead_study.
run_one``; a deterministic evaluation of 5 episodes every steps/10, no diagnostics), resumable, seed-major,
two at a time, on one commit's code; ``--top K`` runs the later seeds only for each task's K best
candidates by seed 0's final return (a successive-halving cut when the budget does not fit every candidate
twice). Writes ``benchmarks/results/screen/screen{,-seeds,-curves}.csv``, ``screen.png`` and
``screen_table.md`` (the suite's formats; time per step relative to ``happo``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lookahead_study as study  # noqa: E402
import suite  # noqa: E402

NORM = {"normalize_observations": True, "normalize_reward": True}
LR = {"ppo": {"learning_rate": 5.0e-4}}
LR_CRITIC = {"critic_kwargs": {"learning_rate": 5.0e-4}}
CANDIDATES: dict[str, dict] = {
    "happo": {"lookahead": False, "regime": "harl", "config": {}},
    "happo-norm": {"lookahead": False, "regime": "harl", "config": {}, "trainer": NORM},
    "happo-grl2": {"lookahead": False, "regime": "grl2", "config": {}},
    "happo-grl2-norm": {"lookahead": False, "regime": "grl2", "config": {}, "trainer": NORM},
    "happo-grl2-lr5e-4": {"lookahead": False, "regime": "grl2", "config": {}, **LR, "trainer": LR_CRITIC},
    "happo-grl2-lr5e-4-norm": {
        "lookahead": False, "regime": "grl2", "config": {}, **LR, "trainer": {**LR_CRITIC, **NORM},
    },
}  # fmt: skip
ONLY = {"happo-grl2-lr5e-4": ("Walker2d-2x3",), "happo-grl2-lr5e-4-norm": ("Walker2d-2x3",)}


def best_candidates(out: Path, env: str, steps: int, names: list[str], k: int) -> list[str]:
    """The ``k`` of ``names`` with the best seed-0 final return on ``env`` (all seed-0 runs must be finished)."""
    finals = {}
    for name in names:
        result = study.run_dir(out, env, steps, name, 0) / "result.json"
        if not result.is_file():
            raise SystemExit(f"--top: {env}'s {name} seed 0 is not finished; run seed 0 first (--seeds 1)")
        finals[name] = json.loads(result.read_text())["curve"][-1]["eval_return"]
    return sorted(names, key=lambda name: -finals[name])[:k]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=",".join(suite.TASKS), help=f"comma-separated, from {list(suite.TASKS)}")
    parser.add_argument("--arms", default=",".join(CANDIDATES), help=f"comma-separated, from {list(CANDIDATES)}")
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seeds", type=int, default=2, help="seeds 0 .. N-1")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (one core each)")
    parser.add_argument("--commit", default="HEAD", help="git commit whose marl_lookahead the runs use")
    parser.add_argument("--out", default="benchmarks/out/screen")
    parser.add_argument("--results", default="benchmarks/results/screen")
    parser.add_argument(
        "--top",
        type=int,
        default=None,
        help="seeds >= 1 only for the K best candidates of each task by seed 0's final return (seed 0 must be done)",
    )
    parser.add_argument("--summarize-only", action="store_true", help="rewrite the outputs, print the table")
    args = parser.parse_args()
    tasks, arms = args.tasks.split(","), args.arms.split(",")
    for flag, names, known in (("--tasks", tasks, suite.TASKS), ("--arms", arms, CANDIDATES)):
        unknown = [n for n in names if n not in known]
        if unknown:
            parser.error(f"{flag} {unknown} are not known; use names from {list(known)}")
    out, results = Path(args.out), Path(args.results)

    def summarize() -> None:
        suite.write_outputs(out, results, "screen", CANDIDATES, "HAPPO preset screen")

    if not args.summarize_only:
        commit, code = study.export_code(args.commit, out)
        print(f"code: {commit} ({code})", flush=True)
        jobs = []
        for seed in range(args.seeds):
            for task in tasks:
                env = suite.TASKS[task][0]
                candidates = [name for name in arms if task in ONLY.get(name, (task,))]
                if seed > 0 and args.top is not None:
                    candidates = best_candidates(out, env, args.steps, candidates, args.top)
                for name in candidates:
                    if (study.run_dir(out, env, args.steps, name, seed) / "result.json").is_file():
                        continue
                    jobs.append((study.run_one, name, CANDIDATES[name], env, seed, args.steps, args.steps // 10,
                                 args.eval_episodes, 0, str(out), commit, str(code)))  # fmt: skip
        print(f"{len(jobs)} runs to do", flush=True)
        suite.run_pool(jobs, args.workers, summarize)
    summarize()
    table = results / "screen_table.md"
    print(table.read_text() if table.is_file() else "no runs", flush=True)


if __name__ == "__main__":
    main()
