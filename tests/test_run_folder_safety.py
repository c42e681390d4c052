"""Run folders someone else wrote, and two writers on one folder: opening a folder executes no code
from it (pickle payloads with a recomputed manifest leave no marker), one writer per folder, a new run
never mixes into an old one, the seed's precedence, and user mistakes as one line with exit status 2."""

import base64
import errno
import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
import torch as th
from stable_baselines3 import PPO

import marl_lookahead as ml
from marl_lookahead import checkpoint, runs
from marl_lookahead.algos.agent_record import AGENTS_FILE, UnsafeCheckpointError
from marl_lookahead.algos.lookahead import LookaheadConfig
from marl_lookahead.checkpoint import MANIFEST
from marl_lookahead.cli import main
from marl_lookahead.run_folder import LOCK_FILE, OVERWRITTEN, RunFolderBusyError, writer_lock
from stubs import Payload, toy_trainer

ENV = "toy/TwoVariable-v0"
TINY = ["--set", "ppo.n_steps=16", "--set", "ppo.batch_size=16", "--no-progress"]
CONFIG = dict(env=ENV, algo="happo", steps=32, seed=0, checkpoint_every=16, ppo=dict(n_steps=16, batch_size=16))


def reseal(folder):
    """Recompute a checkpoint's manifest after tampering (anyone can: it holds unkeyed SHA-256s)."""
    folder = Path(folder)
    files = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST):
        data = path.read_bytes()
        files[path.relative_to(folder).as_posix()] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (folder / MANIFEST).write_text(json.dumps({"format": checkpoint.FORMAT, "files": files}))
    checkpoint.verify_checkpoint(folder)


def one_error_line(err):
    """The CLI's error is one line: one ``marl-lookahead CMD: ...`` line (others are notes such as the
    thread count), and no traceback."""
    return len([line for line in err.splitlines() if line.startswith("marl-lookahead ")]) == 1 and (
        "Traceback" not in err
    )


def rewrite_zip_entry(zip_path, name, content):
    with zipfile.ZipFile(zip_path) as archive:
        entries = {n: archive.read(n) for n in archive.namelist()}
    entries[name] = content
    with zipfile.ZipFile(zip_path, "w") as archive:
        for n, data in entries.items():
            archive.writestr(n, data)


def poison_agent_data(zip_path, marker):
    """SB3's ``data`` entry with its ``policy_class`` replaced by a cloudpickled payload."""
    with zipfile.ZipFile(zip_path) as archive:
        data = json.loads(archive.read("data"))
    data["policy_class"] = {
        ":type:": "<class 'type'>",
        ":serialized:": base64.b64encode(pickle.dumps(Payload(marker))).decode(),
    }
    rewrite_zip_entry(zip_path, "data", json.dumps(data))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished tiny run: final/ and checkpoints/step-16, step-32."""
    folder = tmp_path_factory.mktemp("run") / "seed-0"
    runs.train_run(CONFIG, folder, progress_bar=None, echo=lambda _: None)
    return folder


def copy_run(run_dir, tmp_path):
    target = tmp_path / "seed-0"
    shutil.copytree(run_dir, target)
    return target


def for_every_checkpoint(folder, change):
    for ckpt in [folder / "final", *sorted((folder / "checkpoints").iterdir())]:
        change(ckpt)
        reseal(ckpt)


# ---------------------------------------------------------------------- payloads: no code runs
def test_agent_zip_payload_runs_on_neither_eval_nor_resume_and_loads_with_the_flag(run_dir, tmp_path, capsys):
    folder, marker = copy_run(run_dir, tmp_path), tmp_path / "marker"
    for_every_checkpoint(folder, lambda ckpt: poison_agent_data(ckpt / "agent_0.zip", marker))
    try:  # the payload is real: SB3's own loader runs it
        PPO.load(folder / "final" / "agent_0.zip")
    except Exception:  # noqa: BLE001 -- what SB3 makes of the payload's result does not matter
        pass
    assert marker.exists()
    marker.unlink()

    assert main(["eval", str(folder), "--episodes", "1"]) == 0
    (folder / "final" / MANIFEST).unlink()  # resume from a periodic checkpoint: the trainer is loaded
    assert main(["train", "--resume", str(folder), "--no-progress"]) == 0
    assert "resuming from" in capsys.readouterr().out
    assert not marker.exists()
    assert main(["eval", str(folder), "--episodes", "1", "--trust-pickle"]) == 0  # has agents.json: still no pickle
    assert not marker.exists()


def test_a_folder_without_agent_records_needs_trust_pickle(run_dir, tmp_path, capsys):
    folder, marker = copy_run(run_dir, tmp_path), tmp_path / "marker"
    for_every_checkpoint(folder, lambda ckpt: (ckpt / AGENTS_FILE).unlink())  # as an older version wrote it
    assert main(["eval", str(folder), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "no agents.json (written by an older version)" in err and "--trust-pickle" in err
    assert one_error_line(err)
    with pytest.raises(UnsafeCheckpointError, match="trust_pickle=True"):
        ml.Trainer.load(folder / "final")
    assert main(["eval", str(folder), "--episodes", "1", "--trust-pickle"]) == 0
    ml.Trainer.load(folder / "final", trust_pickle=True).close()
    for_every_checkpoint(folder, lambda ckpt: poison_agent_data(ckpt / "agent_0.zip", marker))
    (folder / "final" / MANIFEST).unlink()
    assert main(["train", "--resume", str(folder), "--no-progress"]) == 2
    assert not marker.exists()


def _torch_payload(marker):
    return pickle.dumps(Payload(marker))


@pytest.mark.parametrize(
    "where",
    [
        "agent_0.zip:policy.optimizer.pth",  # the optimizer state inside the SB3 zip
        "agent_0.zip:policy.pth",
        "critic.pt",
        "rng.pt",
    ],
)
def test_tensor_file_payloads_are_refused_in_one_line(run_dir, tmp_path, capsys, where):
    folder, marker = copy_run(run_dir, tmp_path), tmp_path / "marker"

    def poison(ckpt):
        name, _, entry = where.partition(":")
        if entry:
            rewrite_zip_entry(ckpt / name, entry, _torch_payload(marker))
        else:
            (ckpt / name).write_bytes(_torch_payload(marker))

    for_every_checkpoint(folder, poison)
    shutil.rmtree(folder / "final")  # resume loads the newest checkpoint
    for args in (["eval", str(folder)], ["train", "--resume", str(folder)]):
        for flag in ([], ["--trust-pickle"]):  # tensors are read with weights_only=True either way
            assert main([*args, *flag]) == 2
            err = capsys.readouterr().err
            assert one_error_line(err) and "weights_only" in err, err
    assert not marker.exists()


def test_twin_file_payload_is_refused(tmp_path):
    marker = tmp_path / "marker"
    lookahead = LookaheadConfig.for_env(ENV, model="learned")
    with toy_trainer(ENV, "happo", lookahead=lookahead) as trainer:
        trainer.learn(3 * trainer.n_envs)
        path = trainer.save(tmp_path / "ckpt")
    for name in ("twin.pt", "dynamics.pt"):
        original = (path / name).read_bytes()
        (path / name).write_bytes(_torch_payload(marker))
        reseal(path)
        with pytest.raises(checkpoint.CheckpointError, match="lookahead files .*weights_only"):
            ml.Trainer.load(path)
        (path / name).write_bytes(original)
        reseal(path)
    ml.Trainer.load(path).close()
    assert not marker.exists()


def test_an_agent_with_a_custom_schedule_is_saved_but_loads_only_with_trust_pickle(tmp_path):
    models = ml.agent_models(ENV, seed=0, n_steps=8, batch_size=8, learning_rate=lambda progress: 3e-4 * progress)
    with ml.Trainer(ENV, models, seed=0, log_formats=()) as trainer:
        trainer.learn(8)
        with pytest.warns(UserWarning, match="settings have no JSON record.*learning_rate.*trust_pickle=True"):
            path = trainer.save(tmp_path / "ckpt")
    with pytest.raises(UnsafeCheckpointError, match="agent_0's settings have no JSON record"):
        ml.Trainer.load(path)
    with ml.Trainer.load(path, trust_pickle=True) as loaded:
        assert loaded.models["agent_0"].learning_rate(0.5) == pytest.approx(1.5e-4)


def test_masked_agents_rebuild_as_maskable_ppo(tmp_path):
    env = "toy/MaskedLanes-v0"
    with ml.Trainer(env, ml.agent_models(env, seed=0, n_steps=8, batch_size=8), seed=0, log_formats=()) as trainer:
        trainer.learn(8)
        path = trainer.save(tmp_path / "ckpt")
        want = {agent: model.policy.state_dict() for agent, model in trainer.models.items()}
    with ml.Trainer.load(path) as loaded:
        for agent, model in loaded.models.items():
            assert type(model).__name__ == "MaskablePPO"
            assert all(th.equal(model.policy.state_dict()[k], v) for k, v in want[agent].items())


def test_rebuilt_agents_equal_what_sb3_loads(run_dir):
    trainer = ml.Trainer.load(run_dir / "final")
    with trainer:
        for agent, model in trainer.models.items():
            reference = PPO.load(run_dir / "final" / f"{agent}.zip")
            assert repr(model.policy) == repr(reference.policy)
            got, want = model.policy.state_dict(), reference.policy.state_dict()
            assert all(th.equal(got[k], want[k]) for k in want)
            assert repr(model.policy.optimizer.state_dict()) == repr(reference.policy.optimizer.state_dict())
            for key in ("n_steps", "batch_size", "n_epochs", "gamma", "learning_rate", "seed", "num_timesteps"):
                assert getattr(model, key) == getattr(reference, key)
            assert model.clip_range(0.3) == reference.clip_range(0.3)
            assert model.observation_space == reference.observation_space


# ---------------------------------------------------------------------- one writer per folder
def test_a_second_writer_is_refused_with_the_holders_pid(run_dir, tmp_path, capsys):
    folder = copy_run(run_dir, tmp_path)
    (folder / "final" / MANIFEST).unlink()
    with writer_lock(folder):
        with pytest.raises(RunFolderBusyError, match=f"PID {os.getpid()}"):
            runs.train_run({}, folder, resume=True, progress_bar=None, echo=lambda _: None)
        assert main(["train", "--resume", str(folder), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"{folder} is being written by another process (PID {os.getpid()})" in err and one_error_line(err)
        assert (
            main(["eval", str(folder / "checkpoints" / "step-0000000032"), "--episodes", "1"]) == 0
        )  # readers: no lock
    assert main(["train", "--resume", str(folder), "--no-progress"]) == 0  # released


def test_the_lock_of_a_killed_writer_never_blocks(run_dir, tmp_path, capsys):
    folder = copy_run(run_dir, tmp_path)
    (folder / "final" / MANIFEST).unlink()
    code = "import sys, time; from marl_lookahead.run_folder import writer_lock\nwith writer_lock(sys.argv[1]):\n"
    code += "    print('locked', flush=True); time.sleep(600)\n"
    holder = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(["train", "--resume", str(folder), "--no-progress"]) == 2
        assert f"(PID {holder.pid})" in capsys.readouterr().err
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (folder / LOCK_FILE).read_text().strip() == str(holder.pid)  # the stale file stays ...
    assert main(["train", "--resume", str(folder), "--no-progress"]) == 0  # ... and does not block


def test_two_concurrent_trainers_on_one_out_one_is_refused(tmp_path):
    command = [sys.executable, "-m", "marl_lookahead", "train", ENV, "--steps", "4096", "--out", "runs/x", *TINY]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "runs/x/seed-0/config.yaml").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        second = subprocess.run(
            [*command, "--overwrite", "--set", "ppo.learning_rate=0.001"],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
        )
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    assert second.returncode == 2 and f"(PID {first.pid})" in second.stderr and "Traceback" not in second.stderr
    assert "learning_rate: 0.001" not in (tmp_path / "runs/x/seed-0/config.yaml").read_text()


# ---------------------------------------------------------------------- a new run into an old folder
def test_a_new_run_into_a_run_folder_is_refused_and_overwrite_moves_the_old_one_aside(run_dir, tmp_path, capsys):
    group = tmp_path / "runs"
    copy_run(run_dir, group)
    old_final = (group / "seed-0" / "final" / MANIFEST).read_bytes()
    args = ["train", ENV, "--steps", "16", "--out", str(group), *TINY]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"--resume {group / 'seed-0'}" in err and "--overwrite" in err and one_error_line(err)
    assert (group / "seed-0" / "final" / MANIFEST).read_bytes() == old_final  # untouched
    assert main([*args, "--overwrite"]) == 0
    out = capsys.readouterr().out
    (moved,) = (group / OVERWRITTEN).iterdir()
    assert f"moved the old run in {group / 'seed-0'} to {moved}" in out
    assert (moved / "final" / MANIFEST).read_bytes() == old_final
    assert runs.checkpoint_steps(group / "seed-0" / "final") == 16
    assert not (group / "seed-0" / "checkpoints" / "step-0000000032").exists()


def test_pruning_never_touches_checkpoints_named_after_the_current_one(tmp_path):
    def make(name):
        checkpoint.write_checkpoint(tmp_path / name, lambda d: (d / "x").write_text(name))

    for name in ("step-0000000100", "step-0000000200", "step-0000000300"):  # another run's, named later
        make(name)
    for name in ("step-0000000010", "step-0000000020", "step-0000000030"):
        checkpoint.write_checkpoint(tmp_path / name, lambda d: (d / "x").write_text("new"), keep=2)
    names = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert names == ["step-0000000020", "step-0000000030", "step-0000000100", "step-0000000200", "step-0000000300"]


# ---------------------------------------------------------------------- seed precedence
@pytest.mark.parametrize(
    "file_seed, set_seed, flag, expected",
    [(None, None, None, 0), (7, None, None, 7), (7, 5, None, 5), (7, 5, 3, 3), (None, 5, None, 5), (7, None, 3, 3)],
)
def test_seed_precedence_flag_then_set_then_config_file_then_default(tmp_path, file_seed, set_seed, flag, expected):
    from marl_lookahead.cli import _seeds, _train_config, build_parser

    argv = ["train", ENV, "--out", "x"]
    if file_seed is not None:
        (tmp_path / "run.yaml").write_text(f"seed: {file_seed}\n")
        argv += ["--config", str(tmp_path / "run.yaml")]
    if set_seed is not None:
        argv += ["--set", f"seed={set_seed}"]
    if flag is not None:
        argv += ["--seed", str(flag)]
    args = build_parser().parse_args(argv)
    assert _seeds(args, _train_config(args)) == [expected]


def test_the_run_folder_is_named_by_the_seed_set_in_the_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["train", ENV, "--steps", "16", "--out", "runs", "--set", "seed=5", *TINY]) == 0
    assert (tmp_path / "runs/seed-5/final").is_dir() and not (tmp_path / "runs/seed-0").exists()
    assert "seed: 5" in (tmp_path / "runs/seed-5/config.yaml").read_text()


# ---------------------------------------------------------------------- one line, exit status 2
@pytest.mark.parametrize(
    "setting, message",
    [
        ("env_kwargs.bogus=1", "unknown env_kwargs of toy/TwoVariable-v0 key(s) ['bogus']; allowed: none"),
        ("lookahead.bogus=1", "unknown lookahead key(s) ['bogus']; allowed: advantage,"),
        ("critic_kwargs.bogus=1", "unknown critic_kwargs key(s) ['bogus']; allowed: activation,"),
        ("ppo.policy_kwargs.bogus=1", "unknown ppo.policy_kwargs key(s) ['bogus']; allowed: activation_fn,"),
        ("ppo.seed=1", "unknown ppo key(s) ['seed']"),  # the run's seed is given to each agent
        ("ppo.learning_rate=abc", "ppo.learning_rate must be a positive finite number, got 'abc'"),
        ("ppo.batch_size=0", "ppo.batch_size must be an integer in [2, 1000000000000], got 0"),
        ("ppo.policy_kwargs.net_arch=[0]", "ppo.policy_kwargs.net_arch must be a list of layer widths"),
        ("steps=1000000000000000000000000000000", "config key 'steps' must be an integer in [1, 1000000000000]"),
        ("n_envs=100000000", "config key 'n_envs' must be an integer in [1, 4096]"),
        ("seed=-1", "config key 'seed' must be an integer in [0, 4294967295] or null"),
    ],
)
def test_bad_values_are_one_line_before_anything_is_written(tmp_path, capsys, setting, message):
    assert main(["train", ENV, "--out", str(tmp_path / "runs"), "--set", setting, *TINY]) == 2
    err = capsys.readouterr().err
    assert message in err and one_error_line(err)
    assert not (tmp_path / "runs").exists()


def test_filesystem_errors_are_one_line_naming_the_path(run_dir, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    assert main(["train", ENV, "--steps", "16", "--out", str(tmp_path / "afile" / "sub"), *TINY]) == 2
    err = capsys.readouterr().err
    assert "Not a directory" in err and str(tmp_path / "afile") in err and one_error_line(err)
    assert "last good one is intact" in err


def test_a_full_disk_while_checkpointing_is_one_line_and_the_last_checkpoint_stays(
    run_dir, tmp_path, capsys, monkeypatch
):
    folder = copy_run(run_dir, tmp_path)
    (folder / "final" / MANIFEST).unlink()
    before = (folder / "checkpoints" / "step-0000000032" / MANIFEST).read_bytes()
    real = checkpoint._describe

    def full(path):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(checkpoint, "_describe", full)
    assert main(["train", "--resume", str(folder), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and str(folder) in err
    assert "last good one is intact" in err and one_error_line(err)
    monkeypatch.setattr(checkpoint, "_describe", real)
    assert (folder / "checkpoints" / "step-0000000032" / MANIFEST).read_bytes() == before
    checkpoint.verify_checkpoint(folder / "checkpoints" / "step-0000000032")


def test_internal_bugs_keep_their_traceback_and_debug_shows_any(tmp_path, capsys, monkeypatch):
    def bug(*_args, **_kwargs):
        raise KeyError("internal")

    monkeypatch.setattr(runs, "train_run", bug)
    with pytest.raises(KeyError):
        main(["train", ENV, "--out", str(tmp_path / "r"), *TINY])
    assert main(["train", ENV, "--out", str(tmp_path / "r"), "--set", "ppo.batch_size=0", "--debug", *TINY]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.rstrip().splitlines()[-1].startswith(
        "marl-lookahead train: error: ppo.batch_size"
    )


def test_sigterm_during_start_up_says_it_stopped_before_the_first_checkpoint(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "marl_lookahead", "train", ENV, "--steps", "100000", "--out", "runs", *TINY]
    process = subprocess.Popen(
        command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 120
    while not (tmp_path / "runs/seed-0/config.yaml").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    process.send_signal(signal.SIGTERM)  # building the trainer, before training installs its own handler
    _, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM
    assert "before the first checkpoint" in err or "training stopped by SIGTERM" in err, err
    assert "Traceback" not in err
