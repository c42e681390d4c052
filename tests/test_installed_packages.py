"""The packages of the test extra (and the core ones) are importable and inside their supported ranges:
a stale or drifted environment fails here instead of skipping tests elsewhere."""

import importlib

import pytest
from packaging.version import Version

from marl_lookahead import optional

# distribution -> a module it provides (import names that differ from the distribution's)
MODULES = {
    "gymnasium-robotics": "gymnasium_robotics",
    "imageio-ffmpeg": "imageio_ffmpeg",
    "pyyaml": "yaml",
    "stable-baselines3": "stable_baselines3",
    "sb3-contrib": "sb3_contrib",
    "ray": "ray.tune",
}


def _requirements():
    return [*optional.requirements(), *optional.requirements("test")]


def test_the_test_extra_holds_what_the_suite_exercises():
    names = {r.name for r in optional.requirements("test")}
    assert {"pytest", "hypothesis", "gymnasium-robotics", "jinja2", "mpe2", "imageio-ffmpeg"} <= names
    assert "matplotlib" in {r.name for r in optional.requirements()}  # a core dependency (plots, demo)


@pytest.mark.parametrize("requirement", _requirements(), ids=lambda r: r.name)
def test_installed_importable_and_in_range(requirement):
    version = optional.installed_version(requirement.name)
    assert version is not None, f"{requirement.name} is not installed (`make test` installs it)"
    assert requirement.specifier.contains(Version(version), prereleases=True), (
        f"{requirement.name} {version} is outside the supported range {requirement.specifier}"
    )
    importlib.import_module(MODULES.get(requirement.name, requirement.name.replace("-", "_")))


def test_missing_and_incompatible_are_told_apart(monkeypatch):
    monkeypatch.setattr(optional, "installed_version", lambda package: None)
    with pytest.raises(optional.MissingPackageError, match="feature: needs mpe2, which is not installed"):
        optional.check("mpe2", "feature", "`pip install mpe2`")
    monkeypatch.setattr(optional, "installed_version", lambda package: "9.0")
    with pytest.raises(
        optional.IncompatiblePackageError,
        match=r"needs mpe2>=1.0,<1.3, but mpe2 9.0 is "
        r"installed: outside the supported range; install a supported version with "
        r"`pip install 'mpe2>=1.0,<1.3'`",
    ) as raised:
        optional.check("mpe2", "feature", "`pip install mpe2`")
    assert "not installed" not in str(raised.value)
    with pytest.raises(ValueError, match="'nopackage' is not a requirement of marl-lookahead"):
        optional.supported("nopackage")
    with pytest.raises(ValueError, match="has no extra 'nothing'"):
        optional.requirements("nothing")


@pytest.mark.parametrize(
    "installed, message",
    [
        (
            None,
            "marl-lookahead train: error: mpe/simple_spread-v4: needs mpe2, which is not installed; install it "
            "with `pip install 'marl-lookahead[mpe]'`",
        ),
        (
            "1.1.0",
            "marl-lookahead train: error: mpe/simple_spread-v4: needs mpe2>=1.2,<1.3, but mpe2 1.1.0 is installed",
        ),
    ],
)
def test_cli_names_a_missing_or_unsupported_package_in_one_line(monkeypatch, capsys, tmp_path, installed, message):
    from marl_lookahead.cli import main

    monkeypatch.setattr(optional, "installed_version", lambda package: installed)
    assert main(["train", "mpe/simple_spread-v4", "--steps", "8", "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1 and "Traceback" not in err


def test_cli_names_a_missing_plain_import(monkeypatch, capsys, tmp_path):
    import sys

    from marl_lookahead.cli import main

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "progress.csv").write_text("time/total_timesteps,rollout/ep_rew_mean\n10,1.0\n")
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert main(["plot", str(tmp_path / "run"), "--out", str(tmp_path / "c.png")]) == 2
    assert capsys.readouterr().err == (
        "marl-lookahead plot: error: needs matplotlib, which is not installed; "
        "install it with `pip install matplotlib`\n"
    )
