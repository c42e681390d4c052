"""Who may write a run directory: one process at a time, and a new run only into a folder without one.

:func:`writer_lock` holds an exclusive ``fcntl.flock`` on ``<run_dir>/.lock`` (which records the
holder's PID) for as long as a run trains; a second writer fails at once with
:class:`RunFolderBusyError` naming the folder and that PID. The operating system drops the lock when
its process ends, however it ends, so a lock left by a killed process never blocks. Readers (``eval``,
``plot``) take no lock.

:func:`check_new_run` refuses a new run in a folder that holds one (:class:`RunExistsError` offers
resuming it or ``overwrite``); :func:`move_aside` is what ``overwrite`` does: the old run goes to
``<parent>/.overwritten/<name>-<UTC time>`` (hidden, so plots and sweeps never read it).
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOCK_FILE = ".lock"
OVERWRITTEN = ".overwritten"
# What makes a folder a run directory (see marl_lookahead.runs)
RUN_FILES = ("config.yaml", "progress.csv", "evaluations.csv", "checkpoints", "final")


class RunFolderBusyError(ValueError):
    """Another process is writing the run directory."""


class RunExistsError(ValueError):
    """A new run was asked for in a folder that holds a run already."""


@contextmanager
def writer_lock(run_dir: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive writer lock of the existing directory ``run_dir`` while the block runs.

    :raises RunFolderBusyError: another live process holds it.
    """
    run_dir = Path(run_dir)
    fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise RunFolderBusyError(
                f"{run_dir} is being written by another process (PID {holder}); wait for it to finish or stop it "
                "(a run dir takes one writer at a time)"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield run_dir
    finally:
        os.close(fd)  # releases the lock


def holds_run(run_dir: str | os.PathLike) -> list[str]:
    """The files of :data:`RUN_FILES` in ``run_dir`` ([] when it holds no run)."""
    return [name for name in RUN_FILES if (Path(run_dir) / name).exists()]


def check_new_run(run_dir: str | os.PathLike) -> None:
    """Refuse a new run in ``run_dir`` when it holds one.

    :raises RunExistsError: naming what it holds, with the two ways on.
    """
    found = holds_run(run_dir)
    if found:
        raise RunExistsError(
            f"{run_dir} holds a run already ({', '.join(found)}); continue it with --resume {run_dir}, or start "
            "over with --overwrite (moves the old run aside)"
        )


def move_aside(run_dir: str | os.PathLike) -> Path | None:
    """Move the run in ``run_dir`` to ``<parent>/.overwritten/<name>-<UTC time>``; returns where (None
    when there was none). Call it while holding :func:`writer_lock`: the lock file stays."""
    run_dir = Path(run_dir)
    entries = [p for p in run_dir.iterdir() if p.name != LOCK_FILE] if run_dir.is_dir() else []
    if not holds_run(run_dir):
        return None
    target = run_dir.parent / OVERWRITTEN / f"{run_dir.name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    k = 1
    while target.exists():
        target, k = target.with_name(f"{target.name.rsplit('~', 1)[0]}~{k}"), k + 1
    target.mkdir(parents=True)
    for entry in entries:
        entry.rename(target / entry.name)
    return target
