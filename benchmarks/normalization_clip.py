"""How often observation normalization clips, on real data: load Trainer checkpoints trained with
``normalize_observations=True``, collect and train one more iteration on a copy, and print the fraction
of normalized entries at the clip bound (where the exported zips' folded first layer is not exact),
per agent and for the critic's state, plus the largest |normalized entry| below the bound.

    .venv/bin/python benchmarks/normalization_clip.py CHECKPOINT [CHECKPOINT ...]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch as th

from marl_lookahead.algos import Trainer
from marl_lookahead.algos.rollout import flatten


def clip_report(checkpoint: Path) -> dict[str, float]:
    """``{agent or "state": fraction of entries at the bound}`` of one fresh real iteration."""
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "ckpt"
        shutil.copytree(checkpoint, copy)
        with Trainer.load(copy, verbose=0, log_formats=()) as trainer:
            if trainer.normalizer is None or not trainer.normalizer.observations:
                raise SystemExit(f"{checkpoint}: trained without normalize_observations")
            trainer.learn(trainer.n_envs * trainer.n_steps)
            batch, bound = trainer.last_iteration.batch, trainer.normalizer.clip_observations
            arrays = {agent: part.obs for agent, part in batch.agents.items()} | {"state": batch.state}
            report = {"steps": trainer.num_timesteps}
            for name, x in arrays.items():
                x = np.abs(flatten(x)[flatten(batch.valid)])
                report[name] = float((x >= bound).mean())
                report[f"{name}_max_inside"] = float(x[x < bound].max())
            return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+", type=Path)
    args = parser.parse_args()
    th.set_num_threads(1)
    for checkpoint in args.checkpoints:
        print(checkpoint, clip_report(checkpoint), flush=True)


if __name__ == "__main__":
    main()
