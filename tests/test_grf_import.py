"""GRF registration and errors that need no gfootball (these run in the default test suite)."""

import subprocess
import sys

import pytest

import marl_lookahead as ml

GRF_IDS = ["grf/academy_3_vs_1_with_keeper-v0", "grf/academy_corner-v0", "grf/academy_counterattack_hard-v0"]


def test_registered_without_importing_gfootball():
    code = (
        "import sys, marl_lookahead as ml; ids = ml.list_envs('grf'); ml.spec(ids[0]); "
        "assert 'gfootball' not in sys.modules and 'marl_lookahead.envs.grf' not in sys.modules; print(ids)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str(GRF_IDS)


def test_missing_gfootball_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gfootball", None)  # makes `import gfootball...` raise ImportError
    monkeypatch.setitem(sys.modules, "gfootball.env", None)
    with pytest.raises(ImportError, match=r"make grf.*pip install marl-lookahead\[grf\]"):
        ml.make("grf/academy_3_vs_1_with_keeper-v0")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"scenario": "11_vs_11_stochastic"}, r"scenario must be one of \['academy_3_vs_1_with_keeper'"),
        ({"rewards": "checkpoints"}, r"rewards must be one of \('scoring', 'scoring,checkpoints'\)"),
        ({"n_agents": 0}, "n_agents must be a positive integer, got 0"),
        ({"n_agents": 2.0}, "n_agents must be a positive integer, got 2.0"),
    ],
)
def test_bad_kwargs_fail_before_gfootball_is_needed(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ml.make("grf/academy_3_vs_1_with_keeper-v0", **kwargs)
