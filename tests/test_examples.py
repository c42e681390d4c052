"""Every example runs end to end with a tiny budget (in a subprocess, from a scratch directory)."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

CASES = {
    "wrap_existing_sb3.py": (["--steps", "2000", "--out", "runs/wrap"], "one episode with the reloaded SB3 models"),
    "toy_figure3.py": (["--seeds", "1", "--budget", "320", "--out", "fig3"], "ratio="),
    "halfcheetah_lookahead.py": (["--steps", "4000", "--n-envs", "2", "--out", "hc"], "plot:"),
    "custom_env.py": (["--steps", "800"], "learned projection net: True"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_example_runs(name, tmp_path):
    args, expected = CASES[name]
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert expected in result.stdout


def test_demo_quick(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "marl_lookahead", "demo", "--quick"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Figure 3: samples to R>=3.8" in result.stdout
    assert "hc-lookahead-happo (8k steps) evaluation" in result.stdout
    assert (tmp_path / "runs/demo/figure3/toy_lookahead.png").stat().st_size > 10_000
    assert (tmp_path / "runs/demo/halfcheetah.png").stat().st_size > 10_000
    rows = {row["part"]: row for row in csv.DictReader((tmp_path / "runs/demo/summary.csv").open())}
    assert float(rows["shipped HAPPO (1M steps)"]["mean_return"]) > 6000  # the shipped policy runs
    assert {"hc-happo (8k steps)", "hc-lookahead-happo (8k steps)"} <= set(rows)
    evaluations = list(csv.DictReader((tmp_path / "runs/demo/hc-happo/seed-0/evaluations.csv").open()))
    assert [int(r["steps"]) for r in evaluations] == [4000, 8000]  # the plot's evaluation points
    with Image.open(tmp_path / "runs/demo/halfcheetah.gif") as gif:  # fresh | shipped, side by side
        width, height = gif.size  # 320 x 240 panels under one or two caption lines
        assert gif.n_frames == 21 and width == 640 and 240 + 24 <= height <= 240 + 42
    assert "video: runs/demo/halfcheetah.gif" in result.stdout
