"""Checkpoints: atomic writes, manifests, refusal of partial/corrupt ones, keep-K, resume fallback,
the CSV log across resumes, and what the files may contain."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_lookahead import runs
from marl_lookahead.checkpoint import (
    MANIFEST,
    CheckpointError,
    clean_staging,
    verify_checkpoint,
    write_checkpoint,
)

TINY = dict(env="toy/TwoVariable-v0", algo="happo", seed=0, ppo=dict(n_steps=16, batch_size=16, n_epochs=2))


def files(folder):
    (folder / "weights.pt").write_bytes(bytes(range(256)) * 4)
    (folder / "sub").mkdir()
    (folder / "sub" / "config.json").write_text('{"a": 1}')


def test_written_checkpoint_verifies_and_lists_every_file(tmp_path):
    path = write_checkpoint(tmp_path / "ckpt", files)
    verify_checkpoint(path)
    manifest = json.loads((path / MANIFEST).read_text())
    assert sorted(manifest["files"]) == ["sub/config.json", "weights.pt"]
    assert manifest["files"]["weights.pt"]["bytes"] == 1024 and len(manifest["files"]["weights.pt"]["sha256"]) == 64
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]  # no temp dir left


@pytest.mark.parametrize(
    "damage, problem",
    [
        (lambda p: _flip_byte(p / "weights.pt", 100), r"weights.pt has SHA-256 \w+\.\.\., the manifest says"),
        (lambda p: _truncate(p / "weights.pt", 1000), r"weights.pt has 1000 bytes, the manifest says 1024"),
        (lambda p: (p / "sub" / "config.json").unlink(), r"sub/config.json is missing"),
        (lambda p: (p / "extra.bin").write_bytes(b"x"), r"extra.bin is not in the manifest"),
        (lambda p: (p / MANIFEST).unlink(), r"manifest.json is missing"),
        (lambda p: _truncate(p / MANIFEST, 30), r"manifest.json is unreadable"),
        (
            lambda p: (p / MANIFEST).write_text('{"format": 1, "files": {"../x": {"bytes": 1, "sha256": ""}}}'),
            r"manifest.json is not of the form",
        ),
    ],
)
def test_partial_or_corrupt_checkpoint_is_refused_naming_the_file(tmp_path, damage, problem):
    path = write_checkpoint(tmp_path / "ckpt", files)
    damage(path)
    with pytest.raises(CheckpointError, match=rf"checkpoint .*ckpt is partial or corrupt: {problem}") as error:
        verify_checkpoint(path)
    assert error.value.path == str(path) and len(error.value.problems) == 1


def _flip_byte(file, offset):
    data = bytearray(file.read_bytes())
    data[offset] ^= 0x01
    file.write_bytes(bytes(data))


def _truncate(file, size):
    file.write_bytes(file.read_bytes()[:size])


def test_failed_writer_leaves_the_old_checkpoint_and_no_temp_dir(tmp_path):
    write_checkpoint(tmp_path / "ckpt", files)

    def crash(folder):
        (folder / "half.pt").write_bytes(b"12")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_checkpoint(tmp_path / "ckpt", crash)
    verify_checkpoint(tmp_path / "ckpt")
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]
    write_checkpoint(tmp_path / "ckpt", lambda folder: (folder / "new.json").write_text("{}"))  # replaces it
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == [MANIFEST, "new.json"]


def test_keep_the_last_k_and_never_the_new_one(tmp_path):
    for step in (16, 32, 48, 64):
        write_checkpoint(tmp_path / f"step-{step:010d}", files, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step-0000000048", "step-0000000064"]
    write_checkpoint(tmp_path / "step-0000000008", files, keep=2)  # older by name, but just written
    assert len(list(tmp_path.iterdir())) == 3
    with pytest.raises(ValueError, match="keep=0 is not allowed; it must be a positive finite int or None"):
        write_checkpoint(tmp_path / "x", files, keep=0)


def test_leftovers_of_a_killed_write_are_cleaned(tmp_path):
    write_checkpoint(tmp_path / "final", files)
    (tmp_path / ".step-0000000032.tmp-k2j3").mkdir()
    (tmp_path / "final").rename(tmp_path / ".final.old-4242")  # killed between the two renames
    actions = clean_staging(tmp_path)
    assert len(actions) == 2 and any(line.startswith("restored") for line in actions)
    assert [p.name for p in tmp_path.iterdir()] == ["final"]
    verify_checkpoint(tmp_path / "final")


def test_config_checks_run_values():
    for key, value, allowed in [
        ("keep_checkpoints", 0, "a positive integer or null"),
        ("steps", "many", r"an integer in \[1, 1000000000000\]"),
        ("checkpoint_every", -1, "an integer >= 0"),
        ("seed", 1.5, r"an integer in \[0, 4294967295\] or null"),
    ]:
        with pytest.raises(runs.ConfigError, match=rf"config key '{key}' must be {allowed}.*got {value!r}"):
            runs.validate({key: value})
    assert runs.validate({"keep_checkpoints": None})["keep_checkpoints"] is None


def policy(path, agent):
    from stable_baselines3 import PPO

    return PPO.load(Path(path) / f"{agent}.zip").policy.state_dict()


def assert_same_models(first, second):
    for agent in ("agent_0", "agent_1"):
        a, b = policy(first, agent), policy(second, agent)
        assert all(torch.equal(a[k], b[k]) for k in a), agent


def steps_of(run_dir):
    with (Path(run_dir) / "progress.csv").open() as handle:
        return [int(row["time/total_timesteps"]) for row in csv.DictReader(handle)]


def test_resume_skips_bad_checkpoints_and_continues_from_the_newest_good_one(tmp_path):
    run_dir = tmp_path / "run"
    runs.train_run(
        {**TINY, "steps": 64, "checkpoint_every": 16, "keep_checkpoints": None}, run_dir, echo=lambda _: None
    )
    shutil.copytree(run_dir / "final", tmp_path / "reference")
    ckpts = run_dir / "checkpoints"
    _flip_byte(run_dir / "final" / "agent_0.zip", 500)
    _truncate(ckpts / "step-0000000064" / "critic.pt", 10)
    (ckpts / "step-0000000048" / "rng.pt").unlink()
    (ckpts / ".step-0000000080.tmp-x1").mkdir()  # a write that was killed
    heard = []
    runs.train_run({}, run_dir, resume=True, echo=heard.append)
    assert any("unfinished checkpoint" in line for line in heard)
    skipped = [line for line in heard if line.startswith("skipping")]
    assert len(skipped) == 3
    assert "final: agent_0.zip has SHA-256" in skipped[0].replace(str(run_dir) + "/", "")
    assert "critic.pt has 10 bytes" in skipped[1] and "rng.pt is missing" in skipped[2]
    assert heard[-1] == f"resuming from {ckpts / 'step-0000000032'} at step 32"
    assert sorted(p.name for p in (run_dir / "rejected").iterdir()) == ["final", "step-0000000048", "step-0000000064"]
    assert steps_of(run_dir) == [16, 32, 48, 64]
    assert_same_models(run_dir / "final", tmp_path / "reference")


def test_csv_rows_half_written_or_past_the_checkpoint_are_dropped(tmp_path):
    (tmp_path / "progress.csv").write_text("time/total_timesteps,loss\n16,0.5\n32,0.25\n48,0.125\n64,0.0")
    assert [r["time/total_timesteps"] for r in runs.truncate_csv_log(tmp_path, 64)] == ["16", "32", "48"]
    assert [r["loss"] for r in runs.truncate_csv_log(tmp_path, 32)] == ["0.5", "0.25"]
    (tmp_path / "progress.csv").write_text("time/total_timesteps,loss\n16,0.5\n32\n4")
    assert len(runs.truncate_csv_log(tmp_path, 64)) == 1


def test_rows_survive_a_resume_killed_before_putting_them_back(tmp_path):
    run_dir = tmp_path / "run"
    runs.train_run({**TINY, "steps": 48, "checkpoint_every": 16}, run_dir, echo=lambda _: None)
    shutil.rmtree(run_dir / "final")
    shutil.rmtree(run_dir / "checkpoints" / "step-0000000048")
    runs._write_kept_rows(run_dir, runs.truncate_csv_log(run_dir, 32))  # what a resume saves first,
    (run_dir / "progress.csv").write_text("")  # then the new logger truncates the log, then: kill -9
    runs.train_run({}, run_dir, resume=True, echo=lambda _: None)
    assert steps_of(run_dir) == [16, 32, 48] and not (run_dir / runs.KEPT_ROWS).exists()


def test_checkpoint_files_are_json_npz_or_weights_only_torch(tmp_path):
    """Nothing of ours needs unpickling; only the SB3 zips (cloudpickle inside) are excluded."""
    lookahead = {"warmup_steps": 16, "first_fit_epochs": 2, "fit_steps": 2, "model_rollouts": 16}
    runs.train_run({**TINY, "steps": 32, "lookahead": lookahead}, tmp_path, echo=lambda _: None)
    final = tmp_path / "final"
    names = sorted(p.name for p in final.iterdir())
    assert {"buffer.npz", "dynamics.pt", "twin.pt", "critic.pt", MANIFEST} <= set(names)
    for file in final.iterdir():
        if file.suffix == ".json":
            json.loads(file.read_text())
        elif file.suffix == ".pt":
            torch.load(file, weights_only=True)
        elif file.suffix == ".npz":
            with np.load(file, allow_pickle=False) as arrays:
                [arrays[key] for key in arrays.files]
        else:
            assert file.suffix == ".zip", f"{file.name}: unexpected file type in a checkpoint"
