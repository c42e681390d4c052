"""The suite driver's outputs (``benchmarks/suite.py``) on fabricated runs: per-seed and summary CSVs,
the Table 1 markdown (best bold, average rank) and the figure; nothing is trained."""

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import suite  # noqa: E402

CHEETAH, WALKER = "mamujoco/HalfCheetah-2x3-v0", "mamujoco/Walker2d-2x3-v0"


def fabricated_run(env, arm, seed, returns, wall=10.0, kl=None):
    """A ``result.json`` as the study's runs write it: evaluations every 100 steps, ``wall`` training
    seconds at the end."""
    curve = [
        dict(steps=100 * k, eval_return=float(r), wall_s=wall * k / (len(returns) - 1)) for k, r in enumerate(returns)
    ]
    iterations = [{"steps": 100, "actions/agent_0/mean_out_of_bounds": 0.5, "actions/agent_1/mean_out_of_bounds": 1.5}]
    if kl is not None:
        iterations[0].update(kl_gain=kl, kl_gain_floor=2 * kl)
    return dict(arm=arm, arm_spec=suite.ARMS[arm], env=env, seed=seed, commits=["a" * 40, "b" * 40], curve=curve,
                iterations=iterations)  # fmt: skip


RUNS = [
    fabricated_run(CHEETAH, "happo", 0, [0, 100, 200], wall=10.0),
    fabricated_run(CHEETAH, "happo", 1, [0, 100, 400], wall=10.0),
    fabricated_run(CHEETAH, "lookahead", 0, [0, 300, 500], wall=20.0, kl=-0.1),
    fabricated_run(CHEETAH, "lookahead", 1, [0, 300, 700], wall=20.0, kl=-0.3),
    fabricated_run(CHEETAH, "sb3-ppo", 0, [0, 100, 200], wall=5.0),  # ties with HAPPO's seed-0 final
    fabricated_run(WALKER, "happo", 0, [0, 900, 900], wall=10.0),
    fabricated_run(WALKER, "lookahead", 0, [0, 0, 300], wall=30.0),
]


def write_runs(out, runs, steps=200):
    for run in runs:
        folder = out / "runs" / run["env"].replace("/", "_") / str(steps) / run["arm"] / f"seed{run['seed']}"
        folder.mkdir(parents=True)
        (folder / "result.json").write_text(json.dumps(run))


def test_seed_and_suite_rows_from_fabricated_runs():
    runs = [{**r, "budget": 200} for r in RUNS]
    seeds = suite.seed_rows(runs)
    first = seeds[2]  # lookahead seed 0
    assert (first["final"], first["auc"], first["kl_gain"], first["kl_gain_floor"]) == (500, 800 / 3, -0.1, -0.2)
    assert first["wall_s_per_step"] == 20.0 / 200 and first["mean_out_of_bounds"] == 1.0
    assert first["commit"] == "a" * 12 + "+" + "b" * 12 and math.isnan(seeds[0]["kl_gain"])
    rows = {(r["env"], r["arm"]): r for r in suite.suite_rows(seeds)}
    look = rows[(CHEETAH, "lookahead")]
    assert (look["seeds"], look["final_mean"], look["final_se"]) == (2, 600, pytest.approx(100))
    assert look["auc_mean"] == pytest.approx((800 + 1000) / 6) and look["time_per_step_ratio"] == 2.0
    assert rows[(CHEETAH, "sb3-ppo")]["time_per_step_ratio"] == 0.5  # seed 0 only, against HAPPO's seed 0
    assert (
        rows[(WALKER, "lookahead")]["time_per_step_ratio"] == pytest.approx(3.0)
        and rows[(WALKER, "happo")]["final_se"] == 0
    )


def test_table_has_tasks_as_columns_arms_as_rows_best_in_bold_and_average_ranks():
    rows = [
        dict(env=CHEETAH, arm="happo", final_mean=300.0, final_se=100.0),
        dict(env=CHEETAH, arm="lookahead", final_mean=600.0, final_se=100.0),
        dict(env=CHEETAH, arm="sb3-ppo", final_mean=300.0, final_se=0.0),
        dict(env=WALKER, arm="happo", final_mean=900.0, final_se=10.0),
        dict(env=WALKER, arm="lookahead", final_mean=300.0, final_se=math.nan),
        dict(env=WALKER, arm="mappo", final_mean=200.0, final_se=0.0, seeds=1),
    ]
    lines = suite.table(rows, "final").splitlines()
    assert lines[0] == "| arm | HalfCheetah-2x3 | Walker2d-2x3 | average rank |"
    assert lines[1] == "|---|---|---|---|"
    # ranks: cheetah lookahead 1, happo and sb3 tie at 2.5; walker happo 1, lookahead 2
    assert lines[2] == "| happo | 300 (100) | **900 (10)** | 1.75 |"
    assert lines[3] == "| mappo | - | 200 (n/a) | 3.00 |"  # one seed: no SE
    assert lines[4] == "| lookahead | **600 (100)** | 300 (n/a) | 1.50 |"
    assert lines[5] == "| sb3-ppo | 300 (0) | - | 2.50 |"
    assert len(lines) == 6


def test_write_outputs_writes_the_csvs_figure_and_table_and_keeps_other_machines_rows(tmp_path):
    out, results = tmp_path / "out", tmp_path / "results"
    write_runs(out, RUNS[:5])
    suite.write_outputs(out, results)
    write_runs(tmp_path / "elsewhere", RUNS[5:])  # a second machine's runs, into the same results
    rows = suite.write_outputs(tmp_path / "elsewhere", results)
    with open(results / "suite.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == suite.SUITE_COLUMNS
        table_rows = list(reader)
    assert {(r["env"], r["arm"]) for r in table_rows} == {(r["env"], r["arm"]) for r in RUNS}
    assert len(suite.read_rows(results / "suite-seeds.csv")) == len(RUNS)
    assert tuple(suite.read_rows(results / "suite-seeds.csv")[0]) == suite.SEED_COLUMNS
    assert len(suite.read_rows(results / "suite-curves.csv")) == 3 * len(RUNS)
    assert (results / "suite.png").stat().st_size > 0
    text = (results / "suite_table.md").read_text()
    assert text == suite.table_file(rows)
    assert "| lookahead | **600 (100)** | 300 (n/a) | 1.50 |" in text  # cheetah's lookahead is kept from run 1
    assert np.isclose(suite.read_rows(results / "suite.csv")[0]["final_mean"], 300.0)


@pytest.mark.parametrize("task", list(suite.TASKS))
def test_every_arm_has_a_valid_config_on_every_task(task):
    from marl_lookahead.algos import LookaheadConfig, presets

    env = suite.TASKS[task][0]
    for name, arm in suite.ARMS.items():
        if not arm["lookahead"]:
            continue
        cfg = presets(env, arm.get("algo", "happo"))
        config = LookaheadConfig.from_dict({**cfg["lookahead"], **arm["config"]})
        assert config.forecast == arm["config"]["forecast"], name
        if name == "lookahead":  # the twin arm stays the twin where a task's lookahead=True is twin-free
            assert (config.lookahead_scale, config.experimental.lookahead_epochs) == (1.0, 5)
            assert (config.twin.model_rollouts, config.twin.model_horizon) == (400, 10)


def test_screen_candidates_set_what_they_name_and_the_learning_rate_ones_run_on_walker2d_only():
    import lookahead_study as study
    import screen

    trainer = study.build_trainer(screen.CANDIDATES["happo-grl2-lr5e-4-norm"], WALKER, seed=0, diagnostic_every=0)
    try:
        critic = trainer._config()["critic_kwargs"]
        assert critic["learning_rate"] == 5e-4 and critic["batch_size"] == 100  # merged into grl2's, not replacing
        assert all(model.learning_rate == 5e-4 and model.batch_size == 100 for model in trainer.models.values())
        assert trainer.normalizer is not None and trainer.normalizer.reward
    finally:
        trainer.close()
    assert set(screen.ONLY) == {name for name in screen.CANDIDATES if "lr" in name}
    assert all(tasks == ("Walker2d-2x3",) for tasks in screen.ONLY.values())


def test_screen_top_keeps_the_best_seed_0_candidates_and_refuses_before_seed_0_is_done(tmp_path):
    import json

    import lookahead_study as study
    import screen

    for name, final in (("happo", 100.0), ("happo-norm", 300.0), ("happo-grl2", 200.0)):
        folder = study.run_dir(tmp_path, WALKER, 1000, name, 0)
        folder.mkdir(parents=True)
        (folder / "result.json").write_text(json.dumps({"curve": [{"eval_return": 0.0}, {"eval_return": final}]}))
    assert screen.best_candidates(tmp_path, WALKER, 1000, ["happo", "happo-norm", "happo-grl2"], 2) == [
        "happo-norm",
        "happo-grl2",
    ]
    with pytest.raises(SystemExit, match="happo-grl2-norm seed 0 is not finished"):
        screen.best_candidates(tmp_path, WALKER, 1000, ["happo", "happo-grl2-norm"], 1)


def test_readme_suite_table_is_generated_from_the_committed_csv():
    """The README's suite block is exactly what ``suite.py`` writes from ``benchmarks/results/suite.csv``: a
    hand edit of the table, or a CSV committed without rerunning ``suite.py --summarize-only``, fails here."""
    root = Path(__file__).resolve().parents[1]
    rows = suite.read_rows(root / "benchmarks" / "results" / "suite.csv")
    readme = (root / "README.md").read_text()
    assert suite.readme_block(rows) in readme


def test_update_readme_replaces_only_the_block(tmp_path):
    rows = suite.suite_rows(suite.seed_rows([{**r, "budget": 200} for r in RUNS]), suite.ARMS)
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{suite.README_BEGIN}\nold table\n{suite.README_END}\noutro\n")
    suite.update_readme(readme, rows)
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("\noutro\n") and "old table" not in text
    assert suite.readme_block(rows) in text
    assert "| lookahead | **600 (100)** | 300 (n/a) |" in text  # Walker2d lookahead final 300, one seed
    suite.update_readme(readme, rows)
    assert readme.read_text() == text  # idempotent
    readme.write_text("no block here\n")
    with pytest.raises(ValueError, match="no suite block"):
        suite.update_readme(readme, rows)


def test_targets_compare_happo_with_the_references_and_the_lookahead_with_happo_in_combined_ses():
    rows = suite.suite_rows(suite.seed_rows([{**r, "budget": 200} for r in RUNS]), suite.ARMS)
    text = suite.targets(rows)
    # HalfCheetah: HAPPO 300 (SE 100; AUC 133) vs SB3 200 (AUC 100); lookahead 600 (SE 100): +2.1 combined SEs
    assert "| HalfCheetah-2x3 | 1.50 (met); AUC 1.33 | 0.05 | +300 (+2.1) | - | twin | twin | 2.00x (met), - |" in text
    # Walker2d: one seed each, the twin below HAPPO; no reference row; 3x HAPPO's cost misses the target. The
    # task's default is the twin-free variant, which has no row here, so Walker2d is not counted
    assert "| Walker2d-2x3 | - | 0.26 | -600 (n/a) | - | twin (not above HAPPO) | twin-free | 3.00x, - |" in text
    assert "at least HAPPO - 1 combined SE on 1 of 1 tasks" in text and "HAPPO + 1 SE on 1 (target" in text


def test_the_lookahead_targets_count_each_tasks_default_variant():
    """Walker2d 2x3's `lookahead=True` is the twin-free variant: its row counts there, the twin's does not."""
    assert (suite.default_variant(WALKER), suite.default_variant(CHEETAH)) == ("previous", "lookahead")
    happo = dict(env=WALKER, arm="happo", seeds=2, final_mean=1000.0, final_se=50.0, time_per_step_ratio=1.0)
    twin = dict(happo, arm="lookahead", final_mean=200.0)  # -11 SE
    free = dict(happo, arm="previous", final_mean=1100.0)  # +1.4 SE
    summary = "on {} of 1 tasks (target: all six) and at least HAPPO + 1 SE on {} (target"
    assert summary.format(1, 1) in suite.targets([happo, twin, free])
    free["final_mean"] = 900.0  # -1.4 SE
    assert summary.format(0, 0) in suite.targets([happo, twin, free])


def test_the_better_lookahead_variant_is_named_with_how_far_it_is_above_happo():
    happo = dict(env=CHEETAH, arm="happo", seeds=3, final_mean=1000.0, final_se=50.0, time_per_step_ratio=1.0)
    twin = dict(happo, arm="lookahead", final_mean=1040.0, time_per_step_ratio=1.8)
    free = dict(happo, arm="previous", final_mean=1060.0, time_per_step_ratio=0.9)
    assert suite.gap_in_se(free, happo) == pytest.approx((60.0, 60.0 / math.hypot(50.0, 50.0)))
    text = suite.targets([happo, twin, free])
    assert "| +40 (+0.6) | +60 (+0.8) | twin-free (above, within 1 SE) | twin | 1.80x (met), 0.90x (met) |" in text
    free["final_mean"] = 1200.0
    assert "| twin-free | twin | 1.80x" in suite.targets([happo, twin, free])


@pytest.mark.parametrize("regime", [None, "paper", 3])
def test_the_studys_extra_arms_name_their_regime(regime, monkeypatch, capsys):
    """An extra arm's regime must be one of ``study.REGIMES`` ("default": the task's own preset); a null
    regime would silently train HARL's values, the legacy meaning of None in recorded runs."""
    import lookahead_study as study

    arms = json.dumps({"probe": {"lookahead": True, "regime": regime, "config": {}}})
    monkeypatch.setattr(sys, "argv", ["lookahead_study.py", "--extra-arms", arms, "--arms", "probe"])
    with pytest.raises(SystemExit) as stop:
        study.main()
    assert stop.value.code == 2
    assert f"regime={regime!r} is not allowed" in capsys.readouterr().err
