"""Sweeps (marl_lookahead/sweep.py) on the session's Ray and on local processes, with tiny toy trials."""

import os
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch as th
import yaml
from stable_baselines3 import PPO

from marl_lookahead import runs, sweep
from marl_lookahead.cli import main
from stubs import Payload

TINY = {"n_envs": 16, "ppo": {"n_steps": 1, "batch_size": 16, "n_epochs": 2, "policy_kwargs": {"net_arch": [16]}}}
ENV = "toy/TwoVariable-v0"


def tiny_spec(storage, name, **overrides):
    """2 algos x 2 seeds of 64 steps (4 iterations), evaluated at 32 and 64 steps."""
    return {
        "name": name,
        "storage": str(storage),
        "envs": [ENV],
        "algos": ["mappo", "happo"],
        "seeds": 2,
        "steps": 64,
        "eval": {"every": 32, "episodes": 2},
        "config": TINY,
        **overrides,
    }


def without_wall(rows):
    return repr([{k: v for k, v in r.items() if k != "wall_s"} for r in rows])


@pytest.fixture(scope="module")
def ray_summary(ray_address, tmp_path_factory):
    """The summary of one uninterrupted tiny sweep on Ray."""
    return sweep.sweep(tiny_spec(tmp_path_factory.mktemp("sweeps"), "baseline"))


def test_sweep_summary_equals_the_same_runs_made_with_train(ray_summary, tmp_path):
    sets = [
        "n_envs=16",
        "ppo.n_steps=1",
        "ppo.batch_size=16",
        "ppo.n_epochs=2",
        "ppo.policy_kwargs.net_arch=[16]",
        "eval_every=32",
        "eval_episodes=2",
    ]
    train = ["train", ENV, "--steps", "64", *[a for s in sets for a in ("--set", s)], "--no-progress"]
    out = tmp_path / "train"
    assert main([*train, "--algo", "mappo", "--seeds", "0,1", "--workers", "2", "--out", str(out / "mappo")]) == 0
    for seed in (0, 1):  # one by one
        assert main([*train, "--algo", "happo", "--seed", str(seed), "--out", str(out / "happo")]) == 0
    trials = [
        sweep.Trial(ENV, algo, seed, {}, str(out / algo / f"seed-{seed}"))
        for seed in (0, 1)
        for algo in ("mappo", "happo")
    ]
    one_by_one = sweep.summarize(sweep.evaluation_rows(trials))
    assert [(r["algo"], r["steps"], r["n_seeds"]) for r in ray_summary] == [
        ("mappo", 32, 2),
        ("mappo", 64, 2),
        ("happo", 32, 2),
        ("happo", 64, 2),
    ]
    assert without_wall(ray_summary) == without_wall(one_by_one)


def test_local_backend_gives_the_same_summary(ray_summary, tmp_path):
    local = sweep.sweep(tiny_spec(tmp_path, "local", backend="local", workers=2))
    assert without_wall(local) == without_wall(ray_summary)
    assert without_wall(sweep.read_summary(tmp_path / "local" / sweep.SUMMARY)) == without_wall(local)
    assert (tmp_path / "local" / sweep.CURVES).stat().st_size > 0


def test_failed_trial_restarts_from_its_checkpoint_and_ends_like_an_uninterrupted_run(ray_address, tmp_path):
    marker = tmp_path / "fault"
    env_kwargs = {"marker": str(marker), "fault": "raise", "at_step": 3}  # copies step once per iteration
    spec = {
        "name": "flaky",
        "storage": str(tmp_path),
        "envs": ["test/FaultyTwoVariable-v0"],
        "algos": ["mappo"],
        "seeds": [0],
        "steps": 64,
        "checkpoint_every": 16,
        "max_failures": 1,
        "config": {**TINY, "env_kwargs": env_kwargs},
    }
    sweep.sweep(spec)
    assert marker.exists()  # the fault happened, in iteration 3
    (trial,) = sweep.trials(sweep.check_spec(spec))
    log = (Path(trial.run_dir) / sweep.TRIAL_LOG).read_text()
    assert "resuming from" in log and "step-0000000032" in log
    reference = tmp_path / "reference"  # the same run where the marker exists already: no fault
    runs.train_run(trial.config, reference, progress_bar=None, echo=lambda _: None)
    for agent in ("agent_0", "agent_1"):
        got = PPO.load(Path(trial.run_dir) / "final" / f"{agent}.zip").policy.state_dict()
        want = PPO.load(reference / "final" / f"{agent}.zip").policy.state_dict()
        assert all(th.equal(got[k], want[k]) for k in want)
    assert without_wall(runs.read_evaluations(trial.run_dir)) == without_wall(runs.read_evaluations(reference))


def test_sigkilled_driver_resumes_without_rerunning_finished_trials(ray_address, ray_summary, tmp_path):
    spec_file = tmp_path / "killed.yaml"
    spec_file.write_text(yaml.safe_dump(tiny_spec(tmp_path, "killed", algos=["mappo"])))  # 2 of the 4 trials
    env = {**os.environ, "RAY_ADDRESS": ray_address}
    command = [sys.executable, "-m", "marl_lookahead", "sweep"]
    driver_log = tmp_path / "driver.log"
    with open(driver_log, "wb") as log:
        driver = subprocess.Popen([*command, str(spec_file)], env=env, cwd=tmp_path, stdout=log, stderr=log)
    folder, finished = tmp_path / "killed", []
    # only an upper bound (the loop ends at the first finished trial): generous for a loaded 2-core machine
    deadline = time.monotonic() + 900
    while not finished and time.monotonic() < deadline and driver.poll() is None:
        finished = [p.parent.parent for p in folder.glob("runs/*/*/seed-*/final/manifest.json")]
        time.sleep(0.1)
    exited = driver.poll()
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    assert finished, (
        f"no trial finished before the driver was killed (driver exit code before the kill: {exited}); "
        f"its output:\n{driver_log.read_text()[-2000:]}"
    )
    before = {p: (p / "final" / "manifest.json").stat().st_mtime_ns for p in finished}
    before_csv = {p: (p / "progress.csv").read_bytes() for p in finished}
    result = subprocess.run(
        [*command, "--resume", str(folder)], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900
    )
    assert result.returncode == 0, result.stderr[-2000:]
    for path in finished:  # not run again
        assert (path / "final" / "manifest.json").stat().st_mtime_ns == before[path]
        assert (path / "progress.csv").read_bytes() == before_csv[path]
        assert not (path / sweep.TRIAL_LOG).exists()
    mappo = [row for row in ray_summary if row["algo"] == "mappo"]
    assert without_wall(sweep.read_summary(folder / sweep.SUMMARY)) == without_wall(mappo)


def test_preset_names_a_regime_for_every_trial_and_its_lookahead(tmp_path):
    env = "mamujoco/HalfCheetah-2x3-v0"
    spec = {"storage": str(tmp_path), "envs": [env], "algos": ["happo", "lookahead-happo+e3"], "steps": 8}
    spec["variants"] = {"e3": {"lookahead_epochs": 3}}
    # HalfCheetah 2x3 refines grl2 to 100 x 10 model rollouts
    for preset, epochs, rollouts in (("paper", 5, 100), ("harl", 15, 256), ("grl2", 5, 100)):
        plain, lookahead = sweep.trials(sweep.check_spec({**spec, "preset": preset}))
        assert plain.config["ppo"]["n_epochs"] == lookahead.config["ppo"]["n_epochs"] == epochs
        assert "lookahead" not in plain.config
        settings = lookahead.config["lookahead"]  # every LookaheadConfig field, the variant's over the regime's
        assert (settings["twin"]["model_rollouts"], settings["experimental"]["lookahead_epochs"]) == (rollouts, 3)
    (_, lookahead) = sweep.trials(sweep.check_spec(spec))  # no preset: the variant over the Trainer's defaults
    assert lookahead.config["lookahead"] == {"lookahead_epochs": 3} and lookahead.config["ppo"] == {}
    message = "sweep spec 'preset': preset='grl2' is not allowed for toy/TwoVariable-v0; use 'paper' (its reference"
    with pytest.raises(sweep.SweepSpecError, match=re.escape(message)):
        sweep.check_spec({**spec, "envs": [env, ENV], "preset": "grl2"})
    message = "lookahead-happo+e3 seed 0: lookahead: lookahead_epochs=0 is not allowed"
    with pytest.raises(sweep.SweepSpecError, match=re.escape(message)):
        sweep.check_spec({**spec, "preset": "harl", "variants": {"e3": {"lookahead_epochs": 0}}})


@pytest.mark.parametrize(
    "change, message",
    [
        ({"envs": ["toy/TwoVariabel-v0"]}, "sweep spec 'envs': unknown env id 'toy/TwoVariabel-v0'. Did you mean"),
        ({"algos": ["qmix"]}, "sweep spec 'algos': 'qmix' is not allowed; use ippo, mappo, happo"),
        ({"seedz": 3}, "unknown sweep spec key(s) ['seedz']; known keys: name, storage"),
        ({"config": {"ppo": {"lr": 1}}}, "unknown ppo key(s) ['lr']"),
        ({"resources": {"cpu": 64}}, "sweep spec 'resources' cpu=64 per trial exceeds the Ray cluster's 2 CPU(s)"),
    ],
)
def test_bad_specs_are_one_line_errors(ray_address, tmp_path, capsys, change, message):
    spec_file = tmp_path / "bad.yaml"
    spec_file.write_text(yaml.safe_dump({**tiny_spec(tmp_path, "bad"), **change}))
    assert main(["sweep", str(spec_file)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("marl-lookahead sweep: error: ") and message in err and err.count("\n") == 1
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"name": ".."}, "sweep spec 'name' must be one path component"),
        ({"name": "a/b"}, "sweep spec 'name' must be one path component"),
        (
            {"grid": {f"ppo.{k}": list(range(1, 301)) for k in ("n_epochs", "n_steps", "batch_size")}},
            "has 108000000 trials",
        ),
        ({"seeds": 10**9}, "more seeds than a sweep may have (10000 trials)"),
        ({"steps": 10**30}, "sweep spec 'steps' must be an integer in [1, 1000000000000]"),
        ({"config": {"ppo": {"learning_rate": -1}}}, "ppo.learning_rate must be a positive finite number, got -1"),
        ({"config": {"n_envs": 0}}, "config key 'n_envs' must be an integer in [1, 4096], got 0"),
        ({"eval": 3}, "sweep spec 'eval' must be a mapping"),
    ],
)
def test_specs_are_checked_before_anything_runs(tmp_path, change, message):
    with pytest.raises(sweep.SweepSpecError, match=re.escape(message)):
        sweep.check_spec({**tiny_spec(tmp_path, "checked"), **change})
    assert not list(tmp_path.iterdir())


def test_resume_rebuilds_from_the_spec_and_run_dirs_not_from_tunes_pickle(ray_address, tmp_path):
    spec = sweep.check_spec(tiny_spec(tmp_path, "poisoned", algos=["mappo"], seeds=1))
    folder = sweep.sweep_dir(spec)
    folder.mkdir(parents=True)
    (folder / sweep.SPEC_FILE).write_text(yaml.safe_dump(dict(spec), sort_keys=False))
    (trial,) = sweep.trials(spec)
    runs.train_run(trial.config, trial.run_dir, progress_bar=None, echo=lambda _: None)  # it finished
    marker = tmp_path / "marker"
    (folder / sweep.TUNE_DIR).mkdir()
    (folder / sweep.TUNE_DIR / "tuner.pkl").write_bytes(pickle.dumps(Payload(marker)))
    assert main(["sweep", "--resume", str(folder)]) == 0
    assert not marker.exists() and (folder / sweep.SUMMARY).is_file()
    try:  # with the flag, Tune's pickled state is read (the flag is what allows that)
        main(["sweep", "--resume", str(folder), "--trust-pickle"])
    except Exception:  # noqa: BLE001 -- what Ray makes of the payload's result does not matter
        pass
    assert marker.exists()
