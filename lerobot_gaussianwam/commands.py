"""The package's command lines: how they report a user's error, and running them from
Python (the demo, the study).

A user's error (a bad setting, a mismatched cache, a path that cannot be written, a
full disk) ends a command with one line on stderr naming the command and the
problem, and exit status 2; a traceback means a bug.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shlex
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from .config_errors import ConfigError, MissingPackage
from .envs.libero_setup import LiberoPlusUnavailable
from .files import OutputRefused

# What a path's fault means for the user, by errno.
_PATH_FAULTS = {
    errno.ENOSPC: "no space is left on its device: free some, or write elsewhere",
    errno.EDQUOT: "the disk quota is exceeded: free some space, or write elsewhere",
    errno.EACCES: "permission denied: pass a path you can write to (or read, for an input)",
    errno.EPERM: "the operation is not permitted there: pass another path",
    errno.EROFS: "it is on a read-only file system: pass a writable path",
    errno.ENOENT: "it does not exist: check the path",
    errno.ENOTDIR: "a part of the path is a file, not a directory: check the path",
    errno.EISDIR: "it is a directory where a file is expected: check the path",
    errno.EEXIST: "it exists already: pass a new path",
}


def user_error_message(error: BaseException) -> str | None:
    """The one line a user's error is reported with; None for anything else (a bug)."""
    import draccus

    if isinstance(error, draccus.utils.ParsingError) and error.__cause__ is not None:
        error = error.__cause__  # draccus wraps the config's own message
    if isinstance(
        error,
        ConfigError
        | OutputRefused
        | ValueError
        | LiberoPlusUnavailable
        | CommandFailed
        | MissingPackage
        | draccus.utils.ParsingError,
    ):
        return str(error)
    if isinstance(error, OSError) and error.errno in _PATH_FAULTS:
        where = error.filename if error.filename is not None else "a file it was writing"
        fault = _PATH_FAULTS[error.errno]
        if error.errno == errno.EEXIST and error.filename is not None and Path(error.filename).is_file():
            fault = _PATH_FAULTS[errno.ENOTDIR]  # mkdir of a directory whose path is a file's
        return f"cannot use {where}: {fault} ({error.strerror})"
    return None


@contextlib.contextmanager
def reported_user_errors(command: str) -> Iterator[None]:
    """Run a command's body: a user's error becomes one line on stderr and exit 2."""
    try:
        yield
    except Exception as error:
        message = user_error_message(error)
        if message is None:
            raise
        print(f"{command}: {message}", file=sys.stderr)
        raise SystemExit(2) from None


def installed_command(name: str) -> str:
    """The path of console script ``name`` of this Python's environment, else the one on PATH
    (packages installed with ``pip install --target`` put their scripts in a folder of their own)."""
    own = Path(sys.executable).parent / name
    return str(own) if own.is_file() else (shutil.which(name) or str(own))


class CommandFailed(RuntimeError):
    """A command that a pipeline (the demo, the study) ran exited with an error."""


def run_offline(command: list[str], cwd: Path | None = None, log: Path | None = None) -> None:
    """Run one command line with the Hub and wandb off, shown first as ``$ command``; its output
    goes to the terminal as it comes, or to ``log``. A failure raises CommandFailed naming the
    command and its exit status (with the log's end when there is one)."""
    print("$ " + shlex.join(command), flush=True)
    if log is None:
        result = subprocess.run(command, cwd=cwd, env=offline_environment())
    else:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "w") as out:
            result = subprocess.run(command, cwd=cwd, env=offline_environment(), stdout=out, stderr=subprocess.STDOUT)
    if result.returncode != 0:
        where = f"; the end of {log}:\n{log.read_text()[-3000:]}" if log is not None else ""
        raise CommandFailed(f"{Path(command[0]).name} failed (exit {result.returncode}){where}")


def offline_environment() -> dict[str, str]:
    """This process's environment with the Hub and wandb off: the commands need nothing online."""
    return {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
