"""Writing files and directories so that a reader never sees half of one, and
nothing that the package did not write is ever replaced.

Every file goes to a temporary name in its own directory and is renamed into
place (``os.replace`` is atomic on one filesystem); a directory is built under
a temporary name beside its destination and renamed in whole. Both end with the
permissions the user's umask gives, as files opened the ordinary way do (the
temporary-file functions create them private to the user).

A directory the package writes in whole (an export, a converted checkpoint)
carries a marker file listing what it wrote. Writing one again replaces it
only when the destination is absent, an empty directory, or such an earlier
output of the same kind holding nothing but what its marker lists; anything
else (a user's directory, a training run, a file, ``.``) is refused before any
work starts, with one line naming the path.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

OUTPUT_MARKER = ".gaussianwam_output.json"


class OutputRefused(Exception):
    """A destination the package will not write to; the message names it and the way out."""


def _umask() -> int:
    # os has no getter for the umask: set it and put it back at once.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode ``open()`` gives a new file under this process's umask."""
    return 0o666 & ~_umask()


def directory_mode() -> int:
    """The mode ``mkdir`` gives a new directory under this process's umask."""
    return 0o777 & ~_umask()


@contextlib.contextmanager
def _naming(path: Path) -> Iterator[None]:
    """OSErrors raised without a path (a write on a full disk) name ``path``."""
    try:
        yield
    except OSError as error:
        if error.filename is None and error.errno is not None:
            raise OSError(error.errno, error.strerror, str(path)) from error
        raise


def temporary_glob(name: str) -> str:
    """The glob of the temporary names ``atomic_write_bytes`` writes ``name`` through."""
    return f".{name}.*.tmp"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    with _naming(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, file_mode())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def _give_umask_modes(root: Path) -> None:
    """Every file and directory under ``root`` as the umask would have made it: what a
    writer put there may be private (a copy of a file written through a temporary name)."""
    for path in root.rglob("*"):
        if not path.is_symlink():
            os.chmod(path, directory_mode() if path.is_dir() else file_mode())


def _written_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if not p.is_dir() and p.name != OUTPUT_MARKER)


def _marker(directory: Path) -> dict | None:
    try:
        marker = json.loads((directory / OUTPUT_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) else None


def check_output_directory(destination: Path, kind: str, flag: str = "--output_dir") -> None:
    """Refuse ``destination`` unless writing ``kind`` there loses nothing: it is absent, an
    empty directory, or an earlier ``kind`` written by this package that holds only the
    files it wrote."""
    destination = Path(destination)
    if destination.is_symlink():
        raise OutputRefused(f"{flag}={destination} is a symbolic link; pass the directory itself or a new path")
    if not destination.exists():
        for parent in destination.parents:
            if parent.exists() and not parent.is_dir():
                raise OutputRefused(f"{flag}={destination} cannot be created: {parent} is a file")
        return
    if not destination.is_dir():
        raise OutputRefused(f"{flag}={destination} is a file, not a directory: pass a new directory")
    present = _written_files(destination)
    if not present and not (destination / OUTPUT_MARKER).exists():
        return
    marker = _marker(destination)
    if marker is None or marker.get("kind") != kind:
        what = f"a {marker['kind']}" if marker and "kind" in marker else "not written by this package as a " + kind
        example = ", ".join(present[:3]) + (", ..." if len(present) > 3 else "")
        raise OutputRefused(
            f"{flag}={destination} already exists and is {what} ({len(present)} files: {example}); "
            "pass a new directory, or remove it yourself"
        )
    foreign = sorted(set(present) - set(marker.get("files", [])))
    if foreign:
        raise OutputRefused(
            f"{flag}={destination} is an earlier {kind} but also holds files it did not write "
            f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); pass a new directory, "
            "or move them out"
        )


@contextlib.contextmanager
def atomic_directory(destination: Path, kind: str, flag: str = "--output_dir") -> Iterator[Path]:
    """Yields an empty staging directory; on success it becomes ``destination`` (replacing
    an earlier ``kind`` of this package's there, see ``check_output_directory``), on any
    error it is removed and ``destination`` is left as it was."""
    destination = Path(destination)
    check_output_directory(destination, kind, flag)
    with _naming(destination):
        destination.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{destination.name}.", dir=destination.parent))
    try:
        os.chmod(staging, directory_mode())
        with _naming(destination):
            yield staging
        _give_umask_modes(staging)
        marker = {"written_by": "lerobot_gaussianwam", "kind": kind, "files": _written_files(staging)}
        atomic_write_bytes(staging / OUTPUT_MARKER, json.dumps(marker, indent=1).encode())
        check_output_directory(destination, kind, flag)  # nothing of anybody else's appeared meanwhile
        if destination.exists() and any(destination.iterdir()):
            old = destination.with_name(f".{destination.name}.{uuid.uuid4().hex}.old")
            destination.rename(old)
            staging.rename(destination)
            shutil.rmtree(old)
        else:
            os.replace(staging, destination)  # onto nothing, or an empty directory
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
