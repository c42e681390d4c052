"""Checkpoint directories that are either complete and intact or refused.

:func:`write_checkpoint` lets a writer fill a hidden temp dir next to the target, adds ``manifest.json``
(every file's size and SHA-256), flushes it all to disk and renames the temp dir into place, so a crash
leaves the old checkpoint or the new one, never half of one. :func:`verify_checkpoint` re-checks a
directory against its manifest and raises :class:`CheckpointError` naming each missing, truncated,
altered or unlisted file. The manifest is JSON; nothing here unpickles anything.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from marl_lookahead.validation import check_positive

MANIFEST = "manifest.json"
FORMAT = 1
_TMP, _OLD = ".tmp-", ".old-"  # infixes of the hidden staging dirs: .<name>.tmp-<random suffix>, .<name>.old-<pid>


class CheckpointError(ValueError):
    """A checkpoint that is missing, partial (files missing or truncated) or corrupt (altered bytes).

    :ivar path: the checkpoint directory.
    :ivar problems: one line per bad file (also in the message).
    """

    def __init__(self, message: str, path: str | os.PathLike = "", problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.path, self.problems = str(path), list(problems or [])


def write_checkpoint(path: str | os.PathLike, write_files: Callable[[Path], Any], *, keep: int | None = None) -> Path:
    """Write the checkpoint directory ``path`` atomically; returns ``path``.

    :param write_files: called with an empty temp dir (a sibling of ``path``) to fill.
    :param keep: afterwards delete all but the ``keep`` newest checkpoints among ``path``'s siblings
        (directories with a manifest, newest = last by name, so name them like ``step-0000000032``);
        ``path`` itself is always kept. None keeps them all.
    """
    path = Path(path)
    check_positive("keep", keep, integer=True, none_ok=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}{_TMP}", dir=path.parent))
    try:
        write_files(tmp)
        files = {name: _describe(tmp / name) for name in _files(tmp)}
        (tmp / MANIFEST).write_text(json.dumps({"format": FORMAT, "files": files}, indent=1))
        _fsync(tmp / MANIFEST)
        _fsync(tmp)
        old = path.with_name(f".{path.name}{_OLD}{os.getpid()}")
        if path.exists():
            path.rename(old)
        tmp.rename(path)
        _fsync(path.parent)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if keep is not None:
        prune_checkpoints(path.parent, keep, protect=path)
    return path


def verify_checkpoint(path: str | os.PathLike) -> None:
    """Check ``path`` against its manifest; raises :class:`CheckpointError` listing every bad file."""
    path = Path(path)
    problems = _problems(path) if path.is_dir() else ["it is not a directory"]
    if problems:
        message = f"checkpoint {path} is partial or corrupt: {'; '.join(problems)}"
        raise CheckpointError(message, path, problems)


def prune_checkpoints(parent: str | os.PathLike, keep: int, protect: str | os.PathLike | None = None) -> list[Path]:
    """Delete all but the ``keep`` last-by-name checkpoint dirs (those with a manifest) in ``parent``;
    returns the deleted ones. With ``protect`` (the checkpoint just written) only those sorting before
    it are candidates: ``protect`` and any named after it (not of this run: never written by it) stay."""
    found = sorted(
        p for p in Path(parent).iterdir() if p.is_dir() and not p.name.startswith(".") and (p / MANIFEST).is_file()
    )
    if protect is not None:
        protect = Path(protect)
        found = [p for p in found if p.name <= protect.name]
    doomed = [p for p in found[: max(len(found) - keep, 0)] if p != protect]
    for p in doomed:
        shutil.rmtree(p)
    return doomed


def clean_staging(parent: str | os.PathLike) -> list[str]:
    """Tidy what a killed :func:`write_checkpoint` left in ``parent``: delete temp dirs, and put a
    replaced checkpoint back where its replacement never arrived. Returns one line per action.

    Only call it while no other process writes checkpoints into ``parent``.
    """
    actions = []
    for p in sorted(Path(parent).glob(".*")):
        name, tmp, _ = p.name[1:].partition(_TMP)
        if tmp and p.is_dir():
            shutil.rmtree(p)
            actions.append(f"deleted the unfinished checkpoint {p}")
            continue
        name, old, _ = p.name[1:].partition(_OLD)
        if old and p.is_dir():
            if (p.parent / name).exists():
                shutil.rmtree(p)
                actions.append(f"deleted the replaced checkpoint {p}")
            else:
                p.rename(p.parent / name)
                actions.append(f"restored {p.parent / name} from {p} (its replacement was never written)")
    return actions


def _files(root: Path) -> list[str]:
    """Relative POSIX paths of the regular files under ``root``, the manifest excluded."""
    names = (p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    return sorted(name for name in names if name != MANIFEST)


def _describe(file: Path) -> dict[str, Any]:
    """``{"bytes", "sha256"}`` of ``file``, flushed to disk first."""
    _fsync(file)
    return {"bytes": file.stat().st_size, "sha256": _sha256(file)}


def _sha256(file: Path) -> str:
    digest = hashlib.sha256()
    with file.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _problems(root: Path) -> list[str]:
    try:
        manifest = json.loads((root / MANIFEST).read_text())
    except FileNotFoundError:
        return [f"{MANIFEST} is missing (unfinished, or not written by marl_lookahead.checkpoint)"]
    except (OSError, ValueError) as error:
        return [f"{MANIFEST} is unreadable ({error})"]
    files = _manifest_files(manifest)
    if files is None:
        layout = f"{{'format': {FORMAT}, 'files': {{name: {{'bytes', 'sha256'}}}}}}"
        return [f"{MANIFEST} is not of the form {layout}"]
    problems = [problem for name, entry in files.items() if (problem := _check_file(root, name, entry))]
    return problems + [f"{name} is not in the manifest" for name in _files(root) if name not in files]


def _manifest_files(manifest: Any) -> dict[str, dict[str, Any]] | None:
    """The manifest's ``files`` mapping when it has the written layout, else None."""
    if not (
        isinstance(manifest, dict) and manifest.get("format") == FORMAT and isinstance(manifest.get("files"), dict)
    ):
        return None
    for name, entry in manifest["files"].items():
        safe = name and not name.startswith("/") and ".." not in name.split("/")
        if not (
            safe
            and isinstance(entry, dict)
            and type(entry.get("bytes")) is int
            and isinstance(entry.get("sha256"), str)
        ):
            return None
    return manifest["files"]


def _check_file(root: Path, name: str, entry: dict[str, Any]) -> str | None:
    """What is wrong with one listed file, or None."""
    file = root / name
    if not file.is_file():
        return f"{name} is missing"
    size = file.stat().st_size
    if size != entry["bytes"]:
        return f"{name} has {size} bytes, the manifest says {entry['bytes']} (truncated or overwritten)"
    actual = _sha256(file)
    if actual != entry["sha256"]:
        expected = entry["sha256"][:12]
        return f"{name} has SHA-256 {actual[:12]}..., the manifest says {expected}... (altered bytes)"
    return None
