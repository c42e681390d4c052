"""The paper's Figure 3 through the public Trainer API: MAPPO vs lookahead-MAPPO on TwoVariable.

Both agents start with the deterministic action 0.1 (their action head is set to output 0.1) and all arms
use identical PPO, critic and trainer hyperparameters (the toy preset plus overrides); the lookahead arm
adds ``LookaheadConfig.for_env`` (one plain warm-up iteration, then a small twin refitted every iteration)
and the optional oracle arm runs its lookahead in real env copies (``forecast="oracle"``, steps not counted).
After every iteration the deterministic joint action (a0, a1) is read off the policies. Reported:

(a) real samples until R(a0, a1) >= 3.8 (runs that never get there count as the budget): medians and a
    paired bootstrap 95% CI of the ratio lookahead / MAPPO;
(b) the gap |a1 - a1*| between agent 1's action and its best response to the updated agent 0 (a1* = a0),
    averaged over the first ``gap_iterations`` iterations and the seeds;
(c) a PNG with the learning curves (median and quartiles) and the optimisation paths of seed 0 over the
    reward landscape, and a CSV with every iteration of every run.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from marl_lookahead.algos import LookaheadConfig, Trainer, agent_models, presets
from marl_lookahead.envs.toy import reward_two_variable

ENV = "toy/TwoVariable-v0"
TARGET = 3.8
INITIAL_ACTION = 0.1
ARMS = ("mappo", "lookahead", "oracle")


def joint_action(trainer: Trainer) -> tuple[float, float]:
    """The deterministic actions of agent_0 and agent_1, clipped to [0, 1] as the env does."""
    obs = np.ones(1, dtype=np.float32)
    actions = (trainer.models[a].predict(obs, deterministic=True)[0][0] for a in ("agent_0", "agent_1"))
    a0, a1 = (float(np.clip(action, 0.0, 1.0)) for action in actions)
    return a0, a1


def start_at(models: dict, action: float) -> None:
    """Make every agent's deterministic action ``action``: zero action-head weights, bias = action."""
    with th.no_grad():
        for model in models.values():
            model.policy.action_net.weight.zero_()
            model.policy.action_net.bias.fill_(action)


def run_arm(
    arm: str, seed: int, budget: int, ppo: dict | None = None, trainer_kwargs: dict | None = None
) -> list[dict]:
    """One run of ``arm`` (one of :data:`ARMS`); a row per iteration (the first row is the start)."""
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {ARMS}, got {arm!r}")
    cfg = presets(ENV, "mappo")
    cfg["ppo"].update(ppo or {})
    cfg["trainer"].update(trainer_kwargs or {})
    lookahead: Any = False
    if arm != "mappo":
        lookahead = LookaheadConfig.for_env(ENV, forecast="oracle" if arm == "oracle" else "learned")
    models = agent_models(ENV, seed=seed, **cfg["ppo"])
    start_at(models, INITIAL_ACTION)
    rows = []
    with Trainer(ENV, models, seed=seed, verbose=0, lookahead=lookahead, **cfg["trainer"]) as trainer:
        step = trainer.n_envs * trainer.n_steps
        while True:
            a0, a1 = joint_action(trainer)
            reward = float(reward_two_variable(a0, a1))
            rows.append(dict(arm=arm, seed=seed, samples=trainer.num_timesteps, a0=a0, a1=a1, R=reward))
            if trainer.num_timesteps >= budget:
                return rows
            trainer.learn(step)


def samples_to_target(rows: list[dict], budget: int) -> int:
    """Real samples until the deterministic joint action first scores ``R >= TARGET`` (else ``budget``)."""
    return next((r["samples"] for r in rows if r["R"] >= TARGET), budget)


def mean_gap(rows: list[dict], iterations: int) -> float:
    """Mean |a1 - a0| after each of the first ``iterations`` updates."""
    return float(np.mean([abs(r["a1"] - r["a0"]) for r in rows[1 : iterations + 1]]))


def paired_bootstrap_ratio(
    lookahead: np.ndarray, plain: np.ndarray, n: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """95% CI of median(lookahead) / median(plain), resampling seeds (pairs) with replacement."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(len(plain), size=(n, len(plain)))
    ratios = np.median(lookahead[idx], axis=1) / np.median(plain[idx], axis=1)
    return float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))


@dataclass
class Figure3:
    """What :func:`compare` measured: per-arm samples to the target and gaps, and ratios vs MAPPO."""

    seeds: int
    budget: int
    samples: dict[str, np.ndarray]
    gaps: dict[str, np.ndarray]
    ratios: dict[str, tuple[float, float, float, float]] = field(default_factory=dict)  # ratio, lo, hi, gap cut
    png: Path | None = None
    csv: Path | None = None

    def lines(self, gap_iterations: int) -> list[str]:
        """The human-readable report, ending with the machine-readable line."""
        out = []
        for arm, samples in self.samples.items():
            missed = int((samples >= self.budget).sum())
            out.append(
                f"{arm:>9}: median samples to R >= {TARGET}: {np.median(samples):.0f} "
                f"(quartiles {np.percentile(samples, 25):.0f}-{np.percentile(samples, 75):.0f}, "
                f"{missed} runs never reached it); mean gap |a1 - a0| over the first {gap_iterations} "
                f"iterations: {self.gaps[arm].mean():.4f}"
            )
        for arm, (ratio, lo, hi, reduction) in self.ratios.items():
            out.append(
                f"{arm:>9} / mappo: sample ratio {ratio:.3f} (95% CI {lo:.3f}-{hi:.3f}), gap reduction {reduction:.1%}"
            )
        ratio, lo, hi, reduction = self.ratios["lookahead"]
        out.append(f"ratio={ratio:.3f} ci={lo:.3f},{hi:.3f} gap_reduction={reduction:.3f} seeds={self.seeds}")
        return out


def compare(
    seeds: int = 20,
    budget: int = 3200,
    oracle: bool = False,
    gap_iterations: int = 10,
    out: str | Path | None = None,
    ppo: dict | None = None,
    trainer_kwargs: dict | None = None,
) -> Figure3:
    """Run MAPPO, lookahead-MAPPO (and the oracle arm) for ``seeds`` seeds of ``budget`` real samples.

    With ``out`` it writes ``<out>/runs.csv`` and ``<out>/toy_lookahead.png``.
    """
    arms = ["mappo", "lookahead"] + (["oracle"] if oracle else [])
    runs: dict[str, list[list[dict]]] = {arm: [] for arm in arms}
    for seed in range(seeds):  # one trainer at a time: trainers share torch's global RNG
        for arm in arms:
            runs[arm].append(run_arm(arm, seed, budget, ppo, trainer_kwargs))
    samples = {arm: np.array([samples_to_target(r, budget) for r in runs[arm]]) for arm in arms}
    gaps = {arm: np.array([mean_gap(r, gap_iterations) for r in runs[arm]]) for arm in arms}
    result = Figure3(seeds, budget, samples, gaps)
    for arm in arms[1:]:
        ratio = float(np.median(samples[arm]) / np.median(samples["mappo"]))
        lo, hi = paired_bootstrap_ratio(samples[arm], samples["mappo"])
        result.ratios[arm] = (ratio, lo, hi, float(1 - gaps[arm].mean() / gaps["mappo"].mean()))
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        result.csv, result.png = out / "runs.csv", out / "toy_lookahead.png"
        with open(result.csv, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(runs["mappo"][0][0]))
            writer.writeheader()
            for arm_runs in runs.values():
                for rows in arm_runs:
                    writer.writerows(rows)
        plot(runs, result.png, xmax=min(budget, 2 * max(s.max() for s in samples.values())))
    return result


def plot(runs: dict[str, list[list[dict]]], path: Path, xmax: float) -> None:
    """Learning curves (median, quartiles) and seed 0's optimisation paths over the reward landscape."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (curves, paths) = plt.subplots(1, 2, figsize=(11, 4.5))
    styles = {"mappo": "-", "lookahead": "-", "oracle": "--"}
    for arm, arm_runs in runs.items():
        length = min(len(r) for r in arm_runs)
        x = np.array([row["samples"] for row in arm_runs[0][:length]])
        y = np.array([[row["R"] for row in r[:length]] for r in arm_runs])
        q1, med, q3 = np.percentile(y, [25, 50, 75], axis=0)
        curves.plot(x, med, ls=styles[arm], label=f"{arm} (median of {len(arm_runs)})")
        curves.fill_between(x, q1, q3, alpha=0.2)
    curves.axhline(TARGET, color="gray", ls="--", lw=0.8)
    curves.set_xlim(0, xmax)
    curves.set(xlabel="real env samples", ylabel="R of the deterministic joint action", title="TwoVariable")
    curves.legend()
    grid = np.linspace(0, 1, 201)
    a0, a1 = np.meshgrid(grid, grid)
    shade = paths.contourf(a0, a1, reward_two_variable(a0, a1), levels=30, cmap="Greys")
    fig.colorbar(shade, ax=paths, label="R")
    paths.plot(grid, grid, color="tab:green", lw=0.8, ls=":", label="best response a1* = a0")
    for arm, arm_runs in runs.items():
        path_0 = arm_runs[0]
        paths.plot(
            [r["a0"] for r in path_0], [r["a1"] for r in path_0], marker=".", ls=styles[arm], label=f"{arm}, seed 0"
        )
    paths.set(xlabel="a0", ylabel="a1", xlim=(0, 1.02), ylim=(0, 1.02), title="optimisation paths")
    paths.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
