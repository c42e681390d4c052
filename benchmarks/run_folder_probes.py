"""Probes of opening and writing run folders, as a new user and as an attacker would, through the CLI.

Each probe runs ``python -m marl_lookahead ...`` in a fresh temp dir on tiny toy runs and prints one
Markdown table row: the command, what is expected and what was observed (exit status, the last line
of stderr, whether a payload's marker file appeared). Payloads are pickles that create a marker file
when unpickled, placed in a checkpoint whose manifest is then recomputed (anyone can: it holds
unkeyed SHA-256s).

    .venv/bin/python benchmarks/run_folder_probes.py            # all probes (~3 min on one core)
    .venv/bin/python benchmarks/run_folder_probes.py --no-ray   # without the sweep --resume probe
    .venv/bin/python benchmarks/run_folder_probes.py --only twin,specs
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ENV = "toy/CookPurchaser-v0"
TINY = ["--no-progress", "--set", "ppo.n_steps=16", "--set", "ppo.batch_size=16"]


class Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def cli(*args: str, cwd: Path, **popen) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "marl_lookahead", *args]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600, **popen)


def reseal(folder: Path) -> None:
    files = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and p.name != "manifest.json"):
        data = path.read_bytes()
        files[path.relative_to(folder).as_posix()] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (folder / "manifest.json").write_text(json.dumps({"format": 1, "files": files}))


def zip_entry(zip_path: Path, name: str, content: bytes) -> None:
    with zipfile.ZipFile(zip_path) as archive:
        entries = {n: archive.read(n) for n in archive.namelist()}
    entries[name] = content
    with zipfile.ZipFile(zip_path, "w") as archive:
        for n, data in entries.items():
            archive.writestr(n, data)


def poison_data(zip_path: Path, marker: Path) -> None:
    with zipfile.ZipFile(zip_path) as archive:
        data = json.loads(archive.read("data"))
    serialized = base64.b64encode(pickle.dumps(Payload(marker))).decode()
    data["policy_class"] = {":type:": "<class 'type'>", ":serialized:": serialized}
    zip_entry(zip_path, "data", json.dumps(data).encode())


def checkpoints(run: Path) -> list[Path]:
    return [run / "final", *sorted((run / "checkpoints").glob("step-*"))]


def last_line(result: subprocess.CompletedProcess) -> str:
    lines = [line for line in (result.stderr or result.stdout).splitlines() if line.strip()]
    text = lines[-1] if lines else ""
    return (text[:150] + "...") if len(text) > 150 else text


def observed(result: subprocess.CompletedProcess, marker: Path | None = None) -> str:
    traceback = "; TRACEBACK" if "Traceback" in result.stderr else ""
    payload = "" if marker is None else ("; marker CREATED" if marker.exists() else "; no marker")
    return f"rc {result.returncode}{payload}{traceback}: `{last_line(result)}`"


def row(command: str, expected: str, result: str) -> None:
    print(f"| `{command}` | {expected} | {result} |", flush=True)


def trained(root: Path, name: str = "run", *extra: str) -> Path:
    result = cli("train", ENV, "--steps", "32", "--set", "checkpoint_every=16", "--out", name, *TINY, *extra, cwd=root)
    assert result.returncode == 0, result.stderr
    return root / name / "seed-0"


def probe_payloads(base: Path) -> None:
    for label, poison in [
        ("agent zip data (cloudpickle)", lambda ck, m: poison_data(ck / "agent_0.zip", m)),
        (
            "agent zip `policy.optimizer.pth`",
            lambda ck, m: zip_entry(ck / "agent_0.zip", "policy.optimizer.pth", pickle.dumps(Payload(m))),
        ),
        ("critic.pt", lambda ck, m: (ck / "critic.pt").write_bytes(pickle.dumps(Payload(m)))),
    ]:
        root = Path(tempfile.mkdtemp(dir=base))
        run, marker = trained(root), root / "marker"
        for ck in checkpoints(run):
            poison(ck, marker)
            reseal(ck)
        expected = "rc 0, no marker" if "data" in label else "rc 2 one line, no marker"
        row(f"eval run/seed-0  # payload in {label}", expected, observed(cli("eval", "run/seed-0", cwd=root), marker))
        (run / "final" / "manifest.json").unlink()
        result = cli("train", "--resume", "run/seed-0", "--no-progress", cwd=root)
        row(f"train --resume run/seed-0  # payload in {label}", expected, observed(result, marker))


def probe_twin(base: Path) -> None:
    root = Path(tempfile.mkdtemp(dir=base))
    result = cli(
        "train",
        "toy/TwoVariable-v0",
        "--set",
        "lookahead={model: learned}",
        "--steps",
        "48",
        "--set",
        "n_envs=4",
        "--out",
        "run",
        *TINY,
        cwd=root,
    )
    if result.returncode != 0:
        row("train toy/TwoVariable-v0 --set lookahead={model: learned}", "rc 0", observed(result))
        return
    final, marker = root / "run/seed-0/final", root / "marker"
    (final / "twin.pt").write_bytes(pickle.dumps(Payload(marker)))
    reseal(final)
    row(
        "eval run/seed-0  # payload in the twin file twin.pt",
        "rc 2 one line, no marker",
        observed(cli("eval", "run/seed-0", cwd=root), marker),
    )


def probe_old_format(base: Path) -> None:
    root = Path(tempfile.mkdtemp(dir=base))
    run = trained(root)
    for ck in checkpoints(run):
        (ck / "agents.json").unlink()
        reseal(ck)
    row(
        "eval run/seed-0  # an older version's folder (no agents.json)",
        "rc 2 naming --trust-pickle",
        observed(cli("eval", "run/seed-0", cwd=root)),
    )
    row(
        "eval run/seed-0 --trust-pickle  # the same",
        "rc 0",
        observed(cli("eval", "run/seed-0", "--trust-pickle", cwd=root)),
    )


def probe_sweep_resume(base: Path) -> None:
    root = Path(tempfile.mkdtemp(dir=base))
    spec = {
        "name": "sw",
        "storage": str(root),
        "envs": [ENV],
        "algos": ["mappo"],
        "seeds": 1,
        "steps": 32,
        "config": {"ppo": {"n_steps": 16, "batch_size": 16}},
        "num_cpus": 1,
    }
    (root / "sw.yaml").write_text(json.dumps(spec))
    first = cli("sweep", "sw.yaml", cwd=root)
    if first.returncode != 0:
        row("sweep sw.yaml", "rc 0", observed(first))
        return
    marker = root / "marker"
    (root / "sw/tune/tuner.pkl").write_bytes(pickle.dumps(Payload(marker)))
    row(
        "sweep --resume sw  # payload in tune/tuner.pkl",
        "rc 0, no marker",
        observed(cli("sweep", "--resume", "sw", cwd=root), marker),
    )
    result = cli("sweep", "--resume", "sw", "--trust-pickle", cwd=root)
    row("sweep --resume sw --trust-pickle  # the same", "tuner.pkl unpickled (marker)", observed(result, marker))


def probe_writers(base: Path) -> None:
    root = Path(tempfile.mkdtemp(dir=base))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [
        sys.executable,
        "-m",
        "marl_lookahead",
        "train",
        ENV,
        "--steps",
        "100000",
        "--set",
        "checkpoint_every=512",
        "--out",
        "run",
        *TINY,
    ]
    first = subprocess.Popen(command, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while not list((root / "run/seed-0").glob("checkpoints/step-*/manifest.json")):
        time.sleep(0.05)
    second = cli(
        "train",
        ENV,
        "--steps",
        "4096",
        "--set",
        "ppo.learning_rate=0.001",
        "--out",
        "run",
        "--overwrite",
        *TINY,
        cwd=root,
    )
    row(
        "train ... --out run --overwrite  # while another train writes run/seed-0",
        "rc 2 naming the holder's PID",
        observed(second) + f" (holder PID {first.pid})",
    )
    first.send_signal(signal.SIGKILL)
    first.wait()
    config = (root / "run/seed-0/config.yaml").read_text()
    row(
        "(after it) run/seed-0/config.yaml",
        "the first run's (no learning_rate 0.001)",
        "learning_rate 0.001 absent" if "0.001" not in config else "OVERWRITTEN",
    )
    # resume after the kill -9 of the holder: the stale lock does not block (only resume far enough to see it start)
    env_stop = subprocess.Popen(
        [sys.executable, "-m", "marl_lookahead", "train", "--resume", "run/seed-0", "--no-progress"],
        cwd=root,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(20)
    env_stop.send_signal(signal.SIGTERM)
    out, err = env_stop.communicate(timeout=300)
    done = subprocess.CompletedProcess([], env_stop.returncode, out, err)
    row(
        "train --resume run/seed-0  # after kill -9 of the writer (stale .lock), SIGTERM after 20 s",
        "resumes; rc 143 with the checkpoint to resume from",
        observed(done),
    )


def probe_new_run_into_old(base: Path) -> None:
    root = Path(tempfile.mkdtemp(dir=base))
    trained(root)
    args = ["train", ENV, "--steps", "16", "--set", "ppo.learning_rate=0.001", "--out", "run", *TINY]
    row(
        "train ... --out run  # run/seed-0 holds a finished run",
        "rc 2 offering --resume / --overwrite",
        observed(cli(*args, cwd=root)),
    )
    result = cli(*args, "--overwrite", cwd=root)
    moved = [line for line in result.stdout.splitlines() if "moved" in line]
    row(
        "train ... --out run --overwrite  # the same",
        "rc 0, says where the old run went",
        f"rc {result.returncode}: `{moved[0] if moved else last_line(result)}`",
    )


def probe_seeds(base: Path) -> None:
    root = Path(tempfile.mkdtemp(dir=base))
    (root / "run.yaml").write_text("seed: 7\n")
    for label, extra, expected in [
        ("--set seed=5", ["--set", "seed=5"], "seed-5"),
        ("--config run.yaml (seed: 7)", ["--config", "run.yaml"], "seed-7"),
        ("--config run.yaml --set seed=5", ["--config", "run.yaml", "--set", "seed=5"], "seed-5"),
        (
            "--config run.yaml --set seed=5 --seed 3",
            ["--config", "run.yaml", "--set", "seed=5", "--seed", "3"],
            "seed-3",
        ),
    ]:
        out = f"s{len(list(root.iterdir()))}"
        result = cli("train", ENV, "--steps", "16", "--out", out, *TINY, *extra, cwd=root)
        folders = sorted(p.name for p in (root / out).iterdir()) if (root / out).is_dir() else []
        row(f"train ... {label}", f"rc 0, folder {expected}", f"rc {result.returncode}, folder {', '.join(folders)}")


def probe_specs(base: Path) -> None:
    big = {f"ppo.{k}": list(range(1, 301)) for k in ("n_epochs", "n_steps", "batch_size")}
    for label, change in [
        ("name: ..", {"name": ".."}),
        ("grid 300 x 300 x 300", {"grid": big}),
        ("seeds: 1000000000", {"seeds": 10**9}),
        ("steps: 1e30", {"steps": 1e30}),
        ("config.ppo.learning_rate: -1", {"config": {"ppo": {"learning_rate": -1}}}),
        ("config.n_envs: 0", {"config": {"n_envs": 0}}),
    ]:
        root = Path(tempfile.mkdtemp(dir=base))
        (root / "store").mkdir()
        spec = {"name": "sw", "storage": "store", "envs": [ENV], "algos": ["mappo"], "steps": 32, **change}
        (root / "spec.yaml").write_text(json.dumps(spec))
        tic = time.perf_counter()
        result = cli("sweep", "spec.yaml", "--backend", "local", cwd=root)
        seconds = time.perf_counter() - tic
        written = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.name not in ("spec.yaml", "store"))
        row(
            f"sweep spec.yaml  # {label}",
            "rc 2 one line, nothing written",
            observed(result) + f"; written: {written or 'nothing'}; {seconds:.0f} s",
        )


def probe_mistakes(base: Path) -> None:
    root = Path(tempfile.mkdtemp(dir=base))
    (root / "afile").write_text("")
    for extra in (
        ["--out", "afile/sub"],
        ["--out", "r", "--set", "env_kwargs.bogus=1"],
        ["--out", "r", "--set", "lookahead.bogus=1"],
        ["--out", "r", "--steps", str(10**30)],
        ["--out", "r", "--set", "ppo.learning_rate=abc"],
        ["--out", "r", "--set", "ppo.batch_size=0"],
    ):
        result = cli("train", ENV, *TINY, *extra, cwd=root)
        row(f"train {ENV} {' '.join(extra)}", "rc 2 one line", observed(result))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "marl_lookahead", "train", ENV, "--steps", "100000", "--out", "t", *TINY]
    process = subprocess.Popen(command, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while not (root / "t/seed-0/config.yaml").exists():
        time.sleep(0.01)
    process.send_signal(signal.SIGTERM)
    out, err = process.communicate(timeout=300)
    row(
        "train ... # SIGTERM while the trainer is being built",
        "rc 143, says it stopped before the first checkpoint",
        observed(subprocess.CompletedProcess([], process.returncode, out, err)),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-ray", action="store_true", help="skip the sweep --resume probe (starts Ray)")
    parser.add_argument("--only", help="comma-separated probe names (payloads, twin, old_format, writers, ...)")
    args = parser.parse_args()
    base = Path(tempfile.mkdtemp(prefix="run-folder-probes-"))
    print("| command | expected | observed |")
    print("|---|---|---|")
    try:
        probes = [probe_payloads, probe_twin, probe_old_format, probe_writers, probe_new_run_into_old, probe_seeds]
        probes += [probe_specs, probe_mistakes] + ([] if args.no_ray else [probe_sweep_resume])
        for probe in probes:
            if args.only is None or probe.__name__.removeprefix("probe_") in args.only.split(","):
                probe(base)
    finally:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
