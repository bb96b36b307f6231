"""Run directories have one owner: the command that made them, and one process at a time.

A command that writes a run directory (``train-agent``, ``fit-rnn``, ``evaluate``, ``record``,
``predictor-report``, ``iterate``, ``reproduce``) claims it with :func:`claim_run_dir` for as long as
it works there:

- **one process at a time**: an exclusive ``flock`` on ``RUN_DIR/.safelane.lock`` (an empty file,
  never written: a refused command changes nothing). The kernel drops the lock when its process
  ends, however it ends (a SIGKILL included), so a lock is never stale; a second process is refused
  in one line naming the holder's process id (from ``/proc/locks``). (``flock`` holds on local
  filesystems; on NFS it depends on the mount.)
- **one command**: ``RUN_DIR/.safelane-run.json`` records the command that made the directory. A
  directory made by another command is refused (``fit-rnn --run-dir`` of a ``train-agent`` run would
  overwrite its ``config.json``). A directory made before this record existed is recognised by the
  files only its command writes (:data:`SIGNATURES`).

A refused claim changes nothing; a command that fails after its claim leaves nothing behind that the
claim made (a new directory, its lock and record): bad input never creates a directory or a lock file.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path

from safelane.core.commits import pending, settle
from safelane.core.errors import ConfigError
from safelane.core.fileio import check_directory, read_bounded, write_text_atomic

LOCK_FILE = ".safelane.lock"
"""The file whose ``flock`` a working command holds."""
OWNER_FILE = ".safelane-run.json"
"""The record of the command that made a run directory."""
SIGNATURES: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("reproduce", ("stages.json",), ()),
    ("iterate", ("iterate.json",), ()),
    ("train-agent", ("checkpoint.json", "metrics.csv", "evals.csv"), ()),
    ("fit-rnn", ("predictor.safetensors",), ()),
    ("evaluate", ("evaluation.csv", "evaluation.md"), ()),
    ("predictor-report", ("report.json",), ("predictor.safetensors",)),
)
"""(command, files any of which it alone writes, files whose presence means another command) for
run directories made before :data:`OWNER_FILE` existed."""


def owner_of(run_dir: Path) -> str | None:
    """The command that made ``run_dir`` (its record, else its files), or None for a fresh directory."""
    record = run_dir / OWNER_FILE
    if record.is_file():
        try:
            command = json.loads(read_bounded(record, 4096) or b"").get("command")
        except (OSError, ValueError, AttributeError):
            command = None
        if not isinstance(command, str):
            raise ConfigError(f"{record} is not a run-directory record (edited?); remove it to reclaim "
                              f"{run_dir}")
        return command
    if not run_dir.is_dir():
        return None
    for command, signs, unless in SIGNATURES:
        if any((run_dir / s).exists() for s in signs) and not any((run_dir / u).exists() for u in unless):
            return command
    return None


@contextlib.contextmanager
def claim_run_dir(run_dir: str | os.PathLike, command: str, what: str = "run directory") -> Iterator[Path]:
    """Hold ``run_dir`` for ``command`` for the block; ConfigError (one line) if it cannot be had.

    Refused: a path that is or lies below a file, a directory another process holds, and a directory
    another command made. The directory is created if needed; if the block raises, what the claim
    created (the directory, its lock and record) is removed again.
    """
    run_dir = check_directory(run_dir, what)
    _check_outside_stores(run_dir, what)
    owner = owner_of(run_dir)
    if owner not in (None, command):
        raise ConfigError(f"{what} {run_dir} holds a run of {owner}; {command} makes its own: pick another "
                          "directory")
    created = [p for p in (run_dir, *run_dir.parents) if not p.exists()]
    run_dir.mkdir(parents=True, exist_ok=True)
    made = [p for p in (run_dir / LOCK_FILE, run_dir / OWNER_FILE) if not p.exists()]
    fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    locked = False
    try:
        _lock(fd, run_dir, what)
        locked = True
        settle(run_dir)                     # a replace a killed process left half done (core.commits)
        if owner is None:
            write_text_atomic(run_dir / OWNER_FILE, json.dumps({"command": command, "format": 1}) + "\n")
        yield run_dir
    except BaseException:
        # Only a holder undoes what it made: a refused claim may share a new directory with the process
        # that holds it (both created it at once), whose lock file must stay.
        for path in made if locked else ():
            path.unlink(missing_ok=True)
        for directory in created if locked else ():  # deepest first; only if nothing else is there
            with contextlib.suppress(OSError):
                directory.rmdir()
        raise
    finally:
        os.close(fd)                        # releases the lock


def _check_outside_stores(run_dir: Path, what: str) -> None:
    """Refuse a run directory inside a dataset of a store (a directory holding ``manifests/``).

    ``datasets gc`` owns what lies there: a report written into ``STORE/NAME/files`` would be listed as
    an unreferenced data file and deleted.
    """
    for part in (run_dir.resolve(), *run_dir.resolve().parents):
        if (part / "manifests").is_dir():
            raise ConfigError(f"{what} {run_dir} lies inside the dataset {part} of a store (datasets gc "
                              "would delete what is written there): pick a directory outside the store")


def settle_for_reading(run_dir: str | os.PathLike, wait_s: float = 30.0) -> None:
    """Before reading a run directory's files, finish a commit a killed process left there.

    Free, the directory is taken for the moment of :func:`~safelane.core.commits.settle`. Held, its
    holder may be committing right now (a rename or two): the reader waits for the stage to go, up to
    ``wait_s``. A directory this process cannot lock (read-only) is read as it is: each file of it is
    whole, only a set of them could disagree.
    """
    import time

    run_dir = Path(run_dir)
    if not pending(run_dir):
        return
    try:
        fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        return
    try:
        deadline = time.monotonic() + wait_s
        while pending(run_dir):
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if time.monotonic() > deadline:
                    return
                time.sleep(0.05)
                continue
            settle(run_dir)
            fcntl.flock(fd, fcntl.LOCK_UN)
            return
    finally:
        os.close(fd)


def _lock(fd: int, run_dir: Path, what: str) -> None:
    """Take the exclusive lock on ``fd`` without waiting; ConfigError naming the holder if it is taken.

    Nothing is written into the lock file (a refused command changes no file): the holder is found
    in the kernel's table of locks, ``/proc/locks``.
    """
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = _flock_holder(os.fstat(fd).st_ino)
        who = f"process {pid}" if pid is not None else "another process"
        raise ConfigError(f"{what} {run_dir} is in use by {who}{_command_of(pid)}; wait for it to finish or "
                          "pick another directory") from None


def _flock_holder(inode: int) -> int | None:
    """The process holding a ``flock`` on the file with this inode (Linux ``/proc/locks``), if found."""
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return None
    for line in lines:  # "1: FLOCK  ADVISORY  WRITE 4242 08:01:1234567 0 EOF"
        fields = line.split()
        if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5].rsplit(":", 1)[-1] == str(inode):
            return int(fields[4]) if fields[4].isdigit() else None
    return None


def _command_of(pid: int | None) -> str:
    """`` (safelane COMMAND)`` for a safelane process, else ``""``."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except (OSError, TypeError):
        return ""
    for i, arg in enumerate(argv):
        if arg.endswith(("cli.py", "safelane")) and i + 1 < len(argv) and argv[i + 1]:
            return f" (safelane {argv[i + 1]})"
    return ""
