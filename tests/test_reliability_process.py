"""``marl-lookahead train`` processes killed with SIGKILL, or stopped with SIGINT/SIGTERM, then resumed."""

import csv
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from marl_lookahead import runs
from marl_lookahead.checkpoint import verify_checkpoint

STEPS, EVERY = 192, 32
CONFIG = dict(
    env="toy/TwoVariable-v0",
    algo="happo",
    steps=STEPS,
    seed=0,
    checkpoint_every=EVERY,
    keep_checkpoints=3,
    ppo=dict(n_steps=16, batch_size=16),
)
SEED_DIR = Path("runs/tv/seed-0")


def start_train(cwd, *extra, **popen):
    command = [
        sys.executable,
        "-m",
        "marl_lookahead",
        "train",
        "toy/TwoVariable-v0",
        "--algo",
        "happo",
        "--steps",
        str(STEPS),
        "--out",
        "runs/tv",
        "--no-progress",
        "--set",
        "ppo.n_steps=16",
        "--set",
        "ppo.batch_size=16",
        "--set",
        f"checkpoint_every={EVERY}",
        "--set",
        "keep_checkpoints=3",
        *extra,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen
    )


def wait_for_a_checkpoint(process, run_dir, timeout=120):
    deadline = time.monotonic() + timeout
    while not list((run_dir / "checkpoints").glob("step-*/manifest.json")):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "no checkpoint appeared"
        time.sleep(0.02)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The same run, never interrupted (in this process)."""
    run_dir = tmp_path_factory.mktemp("reference") / "seed-0"
    runs.train_run(CONFIG, run_dir, echo=lambda _: None)
    return run_dir


def rows(run_dir):
    with (run_dir / "progress.csv").open() as handle:
        return [
            {k: v for k, v in row.items() if not k.startswith("time/") or k == "time/total_timesteps"}
            for row in csv.DictReader(handle)
        ]


def assert_same_run(run_dir, reference):
    from stable_baselines3 import PPO

    for agent in ("agent_0", "agent_1"):
        ours = PPO.load(run_dir / "final" / f"{agent}.zip").policy.state_dict()
        theirs = PPO.load(reference / "final" / f"{agent}.zip").policy.state_dict()
        assert all(torch.equal(ours[k], theirs[k]) for k in ours), agent
    ours, theirs = rows(run_dir), rows(reference)
    assert [int(r["time/total_timesteps"]) for r in ours] == list(range(16, STEPS + 1, 16))  # none missing or twice
    assert ours == theirs  # every logged number, time columns aside


def test_kill_9_at_a_random_moment_then_resume(tmp_path, reference):
    process = start_train(tmp_path)
    run_dir = tmp_path / SEED_DIR
    wait_for_a_checkpoint(process, run_dir)
    time.sleep(random.Random(7).uniform(0.0, 1.0))
    assert process.poll() is None, "the run ended before the kill: raise STEPS"
    process.kill()
    process.communicate()
    with (run_dir / "progress.csv").open("a") as handle:
        handle.write("3.9,0.12,1")  # as if killed in the middle of writing a row
    heard = []
    runs.train_run({}, run_dir, resume=True, echo=heard.append)  # what `marl-lookahead train --resume` runs
    assert heard[-1].startswith("resuming from")
    assert_same_run(run_dir, reference)
    assert len(list((run_dir / "checkpoints").iterdir())) <= 3
    assert not [p for p in run_dir.rglob(".*") if p.is_dir()]  # no half-written checkpoint left


def session_processes(sid):
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid:
            found.append(stat.parent.name)
    return found


def assert_stopped_with_a_checkpoint(process, run_dir, signum):
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signum, stderr
    assert f"resume with: marl-lookahead train --resume {SEED_DIR}" in stderr
    assert f"training stopped by {signal.Signals(signum).name} at step" in stderr
    step = int(stderr.split(" at step ")[1].split()[0])
    checkpoint = run_dir / "checkpoints" / f"step-{step:010d}"
    verify_checkpoint(checkpoint)
    assert runs.checkpoint_steps(checkpoint) == step == int(rows(run_dir)[-1]["time/total_timesteps"]) < STEPS
    assert not (run_dir / "final").exists()


def test_sigterm_finishes_the_iteration_checkpoints_and_resumes_exactly(tmp_path, reference):
    process = start_train(tmp_path)
    run_dir = tmp_path / SEED_DIR
    wait_for_a_checkpoint(process, run_dir)
    process.send_signal(signal.SIGTERM)
    assert_stopped_with_a_checkpoint(process, run_dir, signal.SIGTERM)
    runs.train_run({}, run_dir, resume=True, echo=lambda _: None)
    assert_same_run(run_dir, reference)


def test_ctrl_c_with_async_workers_checkpoints_and_leaves_no_process(tmp_path):
    process = start_train(tmp_path, "--set", "vec.backend=async", "--n-envs", "2", start_new_session=True)
    run_dir = tmp_path / SEED_DIR
    wait_for_a_checkpoint(process, run_dir)
    os.killpg(process.pid, signal.SIGINT)  # like Ctrl-C in a terminal: every process of the group gets it
    assert_stopped_with_a_checkpoint(process, run_dir, signal.SIGINT)
    deadline = time.monotonic() + 5
    while session_processes(process.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not session_processes(process.pid)
