"""`marl-lookahead --help` prints without importing the training stack (benchmarks/cli_startup.py
measures its CPU time against `import numpy`)."""

import subprocess
import sys

import pytest

HEAVY = ("torch", "stable_baselines3", "sb3_contrib", "ray", "matplotlib", "mujoco")
SCRIPT = """
import sys
from marl_lookahead.cli import main
try:
    main({argv!r})
except SystemExit as stop:
    assert stop.code == 0, stop.code
print(sorted({{name.split(".")[0] for name in sys.modules}} & set({heavy!r})))
"""


@pytest.mark.parametrize("argv", [["--help"], ["train", "--help"], ["sweep", "--help"], ["demo", "--help"]])
def test_help_imports_nothing_heavy(argv):
    result = subprocess.run(
        [sys.executable, "-c", SCRIPT.format(argv=argv, heavy=HEAVY)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "usage: marl-lookahead" in result.stdout
    assert result.stdout.strip().splitlines()[-1] == "[]"
