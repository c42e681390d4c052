"""GRF registration and errors that need no gfootball (these run in the default test suite)."""

import subprocess
import sys

import pytest

import marl_lookahead as ml
from marl_lookahead import optional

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
    monkeypatch.setattr(optional, "installed_version", lambda package: None)
    with pytest.raises(
        optional.MissingPackageError,
        match=r"GRF envs: needs gfootball, which is not installed; install it with `make grf`"
        r".*pip install marl-lookahead\[grf\]",
    ):
        ml.make("grf/academy_3_vs_1_with_keeper-v0")


def test_broken_gfootball_is_not_called_missing(monkeypatch):
    monkeypatch.setattr(optional, "installed_version", lambda package: "2.10.2")
    monkeypatch.setitem(sys.modules, "gfootball", None)  # makes `import gfootball...` raise ImportError
    monkeypatch.setitem(sys.modules, "gfootball.env", None)
    with pytest.raises(
        optional.IncompatiblePackageError,
        match=r"GRF envs: needs gfootball==2.10.2, but gfootball 2.10.2 is installed: "
        r"ModuleNotFoundError",
    ) as raised:
        ml.make("grf/academy_3_vs_1_with_keeper-v0")
    assert "not installed" not in str(raised.value)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"scenario": "11_vs_11_stochastic"}, r"scenario must be one of \['academy_3_vs_1_with_keeper'"),
        ({"rewards": "checkpoints"}, r"rewards must be one of \('scoring', 'scoring,checkpoints'\)"),
        ({"n_agents": 0}, "n_agents=0 is not allowed; it must be a positive finite int"),
        ({"n_agents": 2.0}, "n_agents=2.0 is not allowed; it must be a positive finite int"),
    ],
)
def test_bad_kwargs_fail_before_gfootball_is_needed(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ml.make("grf/academy_3_vs_1_with_keeper-v0", **kwargs)
