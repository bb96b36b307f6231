"""Crash-safe file writes, directory checks and file hashing, shared by every package.

Writes go to a private temporary directory beside the target, are fsynced, renamed over the target
and the directory entry is fsynced too, so after a crash or power loss a reader sees either the old
file or the new one. A temporary directory is named ``.<name>.<pid>-<random>.tmp``; one left by a
process that no longer runs is removed by the next write of the same file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from safelane.core.errors import ConfigError
from safelane.core.failpoints import crash_point


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_bounded(path: str | os.PathLike, limit: int) -> bytes | None:
    """The bytes of ``path``, or None if it holds more than ``limit``: bounded by what is read.

    ``stat`` cannot bound a read: ``/dev/zero``, ``/dev/urandom`` and a pipe (``<(cmd)``) report size 0
    and never end. At most ``limit + 1`` bytes are read, whatever the file is.
    """
    with open(path, "rb") as fh:
        data = fh.read(limit + 1)
    return None if len(data) > limit else data


def fsync_path(path: str | os.PathLike) -> None:
    """Fsync a file or a directory (a directory's fsync makes its entries durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def pid_alive(pid: int) -> bool:
    """Whether a process with this id runs on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(directory: Path, prefix: str) -> None:
    """Remove ``<prefix>*.tmp`` entries of ``directory`` whose writer process is gone."""
    for stale in directory.glob(f"{prefix}*.tmp"):
        owner = stale.name[len(prefix):].split("-", 1)[0]
        if owner.isdigit() and pid_alive(int(owner)):
            continue
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)


def replace_atomically(path: str | os.PathLike, write: Callable[[str], None]) -> None:
    """Create ``path`` by ``write(tmp)`` in a private temporary directory, fsync, rename, fsync.

    An interruption leaves the previous ``path`` (if any) untouched. Anything ``write`` creates
    beside ``tmp`` (some writers make their own temporaries) goes with the directory.
    """
    path = Path(path)
    remove_stale_temporaries(path.parent, f".{path.name}.")
    tmp_dir = path.parent / f".{path.name}.{os.getpid()}-{os.urandom(4).hex()}.tmp"
    tmp_dir.mkdir()
    try:
        tmp = tmp_dir / path.name
        write(str(tmp))
        fsync_path(tmp)
        os.chmod(tmp, 0o644)
        crash_point(f"before-replace:{path.name}")
        os.replace(tmp, path)
        fsync_path(path.parent)
        crash_point(f"after-replace:{path.name}")
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` with :func:`replace_atomically`."""
    replace_atomically(path, lambda tmp: Path(tmp).write_text(text))


def check_directory(path: str | os.PathLike, what: str) -> Path:
    """``path`` as a Path if it is a directory or can become one; ConfigError naming ``what`` if not.

    Refuses an existing non-directory and a path below a file, before anything is created, so bad
    input never leaves an empty directory behind.
    """
    path = Path(path)
    for part in (path, *path.parents):
        if part.exists():
            if not part.is_dir():
                where = "is" if part == path else f"is below {part}, which is"
                raise ConfigError(f"{what} {path} {where} not a directory")
            if not os.access(part, os.W_OK | os.X_OK):
                raise ConfigError(f"{what} {path}: {part} is not writable")
            return path
    return path


def check_file_target(path: str | os.PathLike, what: str) -> Path:
    """``path`` as a Path if a file can be written there (its directory exists, it is no directory)."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what} {path} is a directory; give a file name")
    if not path.parent.is_dir():
        raise ConfigError(f"{what} {path}: directory {path.parent} does not exist")
    return path
