"""Shared test settings: single-threaded torch and headless MuJoCo rendering."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # torch is a dependency; this only keeps env-only test runs importable
    pass


@pytest.fixture(scope="session")
def ray_address():
    """One embedded Ray for the whole session (2 CPUs, no dashboard); its workers import tests/ray_envs.py
    and register its envs. Yields the address other drivers join it at."""
    import ray

    tests = os.path.dirname(os.path.abspath(__file__))
    path = os.pathsep.join(p for p in (tests, os.environ.get("PYTHONPATH")) if p)
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": path}, "worker_process_setup_hook": "ray_envs.register"},
    )
    import ray_envs

    ray_envs.register()
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


# Skips are allowed only for the extras `make test` does not install, GRF and SMAX, and each such skip
# names its make target. Any other skip fails, so a package of the test extra cannot go missing quietly.
ALLOWED_SKIPS = ("make test-grf", "make test-smax")


def _skip_policy(report) -> None:
    if not report.skipped or hasattr(report, "wasxfail"):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    if not any(target in reason for target in ALLOWED_SKIPS):
        report.outcome = "failed"
        report.longrepr = (
            f"skipped ({reason}), but only the GRF and SMAX tests may skip, naming {' or '.join(ALLOWED_SKIPS)}"
        )


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _skip_policy(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _skip_policy(outcome.get_result())
