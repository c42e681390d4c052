"""Generated MuJoCo XML files, written once into a user cache directory (never into the package).

Files are named by a hash of their content and written to a unique temporary file that is then
``os.replace``-d into place, so concurrent processes never see a partial file or clobber each other.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import mujoco

CACHE_ENV_VAR = "MARL_LOOKAHEAD_CACHE"


def cache_dir() -> Path:
    """``$MARL_LOOKAHEAD_CACHE``, else ``$XDG_CACHE_HOME/marl_lookahead`` or ``~/.cache/marl_lookahead``,
    each with a ``mamujoco`` subfolder; falls back to the system temp dir when that is not writable."""
    root = os.environ.get(CACHE_ENV_VAR) or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
        "marl_lookahead",
    )
    for candidate in (Path(root), Path(tempfile.gettempdir()) / f"marl_lookahead-{os.getuid()}"):
        folder = candidate / "mamujoco"
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(folder, os.W_OK):
            return folder
    raise OSError(f"no writable cache directory for generated MuJoCo models (set ${CACHE_ENV_VAR})")


def cached_xml(stem: str, text: str, build: Callable[[str], str] | None = None) -> str:
    """Path of a file holding ``text``, or ``build(text)`` (named ``{stem}-{hash}.xml``), writing it if
    needed; ``build`` runs only then. The hash covers ``text`` and, with ``build``, the MuJoCo version
    (a build may compile the text)."""
    key = text if build is None else f"{text}\nmujoco {mujoco.__version__}"
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    folder = cache_dir()
    path = folder / f"{stem}-{digest}.xml"
    if not path.exists():
        content = text if build is None else build(text)
        handle, temporary = tempfile.mkstemp(dir=folder, prefix=f".{stem}-", suffix=".tmp")
        try:
            with os.fdopen(handle, "w") as file:
                file.write(content)
            os.replace(temporary, path)
        except BaseException:
            if os.path.exists(temporary):
                os.remove(temporary)
            raise
    return str(path)
