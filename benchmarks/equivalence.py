"""Are two codes' learning curves the same within noise? Final return and AUC of one arm of two
``benchmarks/lookahead_study.py`` output folders (e.g. an old commit's and a new one's), at a common
budget.

    python benchmarks/equivalence.py OLD_OUT NEW_OUT --arm happo-grl2 --budget 128000
    python benchmarks/equivalence.py OLD_OUT NEW_OUT --budget 304000   # the study's last evaluation of 300k
    python benchmarks/equivalence.py OLD_OUT NEW_OUT --arm lookahead-grl2-400 --new-arm lookahead-grl2-400-raw \
        --budget 304000   # the new side under another arm name (the same settings spelled for the newer code)

Per seed, the curve (``progress.json`` or ``result.json`` of the study, so unfinished runs count up to
their last saved evaluation) is cut at ``--budget`` steps: "final" is the evaluation at the budget, "AUC"
the mean of the evaluations up to it (the study's AUC). Prints each side's mean +- standard error over
its seeds and whether the difference is within one combined standard error sqrt(se_old^2 + se_new^2).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def curves(out: Path, env: str, steps: int, arm: str) -> dict[int, list[dict]]:
    """``{seed: curve}`` of every run of ``arm`` under a study output folder."""
    found = {}
    for folder in sorted((out / "runs" / env.replace("/", "_") / str(steps) / arm).glob("seed*")):
        for name in ("result.json", "progress.json"):
            if (folder / name).is_file():
                found[int(folder.name[4:])] = json.loads((folder / name).read_text())["curve"]
                break
    return found


def mean_se(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--arm", default="happo-grl2")
    parser.add_argument("--new-arm", help="the new side's arm, when its name differs (default: --arm)")
    parser.add_argument("--env", default="mamujoco/HalfCheetah-2x3-v0")
    parser.add_argument("--steps", type=int, default=300_000, help="the study's --steps (its folder name)")
    parser.add_argument(
        "--budget", type=int, required=True, help="cut every curve here: env steps of an evaluation (e.g. 304000)"
    )
    args = parser.parse_args()
    sides = {}
    for name, out, arm in (("old", args.old, args.arm), ("new", args.new, args.new_arm or args.arm)):
        rows = {}
        for seed, curve in curves(out, args.env, args.steps, arm).items():
            points = [p for p in curve if p["steps"] <= args.budget]
            if points and points[-1]["steps"] == args.budget:
                rows[seed] = (points[-1]["eval_return"], float(np.mean([p["eval_return"] for p in points])))
        if not rows:
            raise SystemExit(f"{out}: no run of {arm} has an evaluation at --budget {args.budget} steps")
        sides[name] = rows
        print(
            f"{name}: seeds {sorted(rows)}; "
            + ", ".join(f"seed {s}: final {f:.1f} AUC {a:.1f}" for s, (f, a) in rows.items())
        )
    for i, metric in enumerate(("final", "AUC")):
        (mo, so), (mn, sn) = (mean_se([r[i] for r in sides[k].values()]) for k in ("old", "new"))
        combined = math.hypot(so, sn)
        verdict = "within" if abs(mn - mo) <= combined else "NOT within"
        print(
            f"{metric:5s} at {args.budget}: old {mo:.1f} +- {so:.1f}, new {mn:.1f} +- {sn:.1f}, "
            f"difference {mn - mo:+.1f} ({verdict} one combined SE {combined:.1f})"
        )


if __name__ == "__main__":
    main()
