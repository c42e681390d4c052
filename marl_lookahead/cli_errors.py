"""How the console script ends: every user mistake as one line on stderr with exit status 2.

:func:`run_command` runs a subcommand and maps, by exception type:

* a bad argument or config (``ValueError`` and its subclasses: unknown keys, bad values, a run folder
  that holds a run or is locked by another writer, an unsafe checkpoint), ``FileNotFoundError``, a
  missing or unsupported optional package (``ImportError``): one line, status 2;
* an ``OSError`` of the filesystem (permission denied, read-only, not a directory, disk full, ... also
  when it caused another error): one line naming the path, saying that checkpoints are written
  atomically, so the last good one is intact; status 2;
* a failed run (an env copy that raised, hung or returned NaN/inf; a non-finite loss): one line, status 1;
* SIGINT / SIGTERM: 128 + the signal number, with a line saying where training stopped (during
  start-up: before the first checkpoint).

Anything else is a bug and keeps its traceback; ``debug=True`` (``--debug``) prints the traceback of
every error, then the line.
"""

from __future__ import annotations

import errno
import signal
import sys
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager

FILESYSTEM_ERRNOS = {
    errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.ENOTDIR, errno.EISDIR,
    errno.EEXIST, errno.ENAMETOOLONG, errno.EFBIG, errno.ENOTEMPTY, errno.EMFILE,
}  # fmt: skip


class StoppedDuringStartup(BaseException):
    """SIGTERM arrived before training took over the signal (it then checkpoints and stops)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@contextmanager
def stop_on_sigterm() -> Iterator[None]:
    """While active, SIGTERM raises :class:`StoppedDuringStartup` (instead of ending the process without
    a word); training replaces this handler with its own while it runs."""
    try:
        previous = signal.signal(signal.SIGTERM, _raise_stopped)
    except ValueError:  # not the main thread: leave the signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _raise_stopped(signum: int, _frame: object) -> None:
    raise StoppedDuringStartup(signum)


def filesystem_error(error: BaseException) -> OSError | None:
    """The filesystem ``OSError`` that ``error`` is or was caused by (its ``__cause__`` / ``__context__``
    chain), else None."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, OSError) and error.errno in FILESYSTEM_ERRNOS:
            return error
        error = error.__cause__ or error.__context__
    return None


def run_command(command: str, func: Callable[[], int], debug: bool = False) -> int:
    """Run ``func`` (a subcommand) and turn its errors into one line and an exit status (see module doc)."""
    from marl_lookahead.envs.vector import EnvTimeoutError, EnvWorkerError
    from marl_lookahead.runs import TrainingInterrupted

    prefix = f"marl-lookahead {command}".rstrip()

    def fail(line: str, status: int) -> int:
        if debug:
            traceback.print_exc()
        print(f"{prefix}: {line}", file=sys.stderr)
        return status

    try:
        with stop_on_sigterm():
            return func()
    except (EnvWorkerError, EnvTimeoutError, FloatingPointError) as error:  # FloatingPointError: NaN/inf
        return fail(f"error: {error}", 1)
    except ImportError as error:
        return fail(f"error: {missing_package(error)}", 2)
    except TrainingInterrupted as stopped:
        return fail(str(stopped), 128 + stopped.signum)
    except StoppedDuringStartup as stopped:
        name = signal.Signals(stopped.signum).name
        line = (
            f"stopped by {name} during start-up, before the first checkpoint (nothing was trained; `train --resume` "
            "on its run dir starts it again from step 0)"
        )
        return fail(line, 128 + stopped.signum)
    except KeyboardInterrupt:
        return fail("interrupted", 128 + signal.SIGINT)
    except Exception as error:
        if (fs := filesystem_error(error)) is not None:
            where = f" {fs.filename}" if fs.filename else ""
            return fail(
                f"error: {fs.strerror or fs}:{where} (checkpoints are written atomically: the last good one is intact)",
                2,
            )
        if isinstance(error, (ValueError, FileNotFoundError)):  # UserError is a ValueError too
            return fail(f"error: {' '.join(str(error).split())}", 2)
        raise


def missing_package(error: ImportError) -> str:
    """One line for an ImportError: ours (optional.py) already say what to do; a bare one is told apart
    into "not installed" (with the install command) and "installed but does not import"."""
    from marl_lookahead import optional

    package = (error.name or "").split(".")[0]
    if isinstance(error, (optional.MissingPackageError, optional.IncompatiblePackageError)) or not package:
        return " ".join(str(error).split()) or type(error).__name__
    if isinstance(error, ModuleNotFoundError):
        return f"needs {package}, which is not installed; install it with `pip install {package}`"
    version = optional.installed_version(package) or "(version unknown)"
    return f"{package} {version} is installed but does not import ({error}); this release may not support it"
