"""Replace several files of a directory as one commit: all of the new ones, or none of them.

A single file is replaced atomically by a rename (:func:`~safelane.core.fileio.replace_atomically`);
a fit's outputs are a dozen files (its report, figures, ``config.json`` and the artifact), and a kill
between two renames would leave a report that describes another artifact. So the new files are first
written into a **stage**, ``DIR/.commit-PID-RANDOM/``; then its record ``COMMIT.json`` is written
(fsynced, atomically): the commit point, listing every step (a staged file renamed over its target, or
an old file that the new set lacks removed); then the steps run and the stage is removed.

A process killed before the record leaves only a stage, which the next :func:`settle` drops; one killed
after it leaves a recorded stage, which the next :func:`settle` finishes (every step is idempotent: a
rename whose staged file is gone already ran). :func:`~safelane.core.rundirs.claim_run_dir` settles the
directory it claims, and readers of a run directory's files (a frozen predictor's load) settle it
first, so no reader acts on a half-replaced set.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from safelane.core.errors import SafelaneError
from safelane.core.failpoints import crash_point
from safelane.core.fileio import fsync_path, pid_alive, read_bounded, write_text_atomic

STAGE_PREFIX = ".commit-"
"""Name prefix of a stage directory: ``.commit-PID-RANDOM``."""
RECORD = "COMMIT.json"
"""The stage's record; its presence is the commit point."""
MAX_RECORD_BYTES = 64 << 10
"""Largest record read back (a commit lists a few dozen steps)."""


class CommitError(SafelaneError):
    """A stage's record is unreadable or names a path outside its directory."""


class StagedCommit:
    """New files of ``directory``, written into a stage, then committed together.

    Use as a context manager: a block that raises before :meth:`commit` removes the stage (nothing of
    it reaches the directory).

    Args:
        directory: the directory whose files are replaced.
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.stage = self.directory / f"{STAGE_PREFIX}{os.getpid()}-{os.urandom(4).hex()}"
        self.committed = False

    def __enter__(self) -> StagedCommit:
        self.stage.mkdir(parents=True)
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if not self.committed:
            shutil.rmtree(self.stage, ignore_errors=True)

    def path(self, name: str) -> Path:
        """Where a new file ``name`` is written before the commit."""
        return self.stage / _plain(name)

    def commit(self, steps: list[tuple[str | None, str]]) -> None:
        """Record ``steps``, then run them in order.

        ``(staged, target)`` renames the staged file over ``target``; ``(None, target)`` removes
        ``target`` (an old file the new set does not have).
        """
        record = [[None if s is None else _plain(s), _plain(t)] for s, t in steps]
        write_text_atomic(self.stage / RECORD, json.dumps({"format": 1, "steps": record}) + "\n")
        self.committed = True
        roll_forward(self.stage)


def roll_forward(stage: Path) -> None:
    """Run the recorded steps of ``stage`` that have not run yet, then remove it."""
    directory = stage.parent
    for staged, target in _steps(stage):
        crash_point(f"commit:{target}")
        if staged is None:
            (directory / target).unlink(missing_ok=True)
        elif (stage / staged).exists():
            os.replace(stage / staged, directory / target)
    fsync_path(directory)
    shutil.rmtree(stage, ignore_errors=True)


def settle(directory: str | os.PathLike) -> None:
    """Finish the recorded commits a killed process left in ``directory`` and drop unrecorded stages.

    The caller holds the directory (its run-directory lock): a stage of a live process that is not yet
    recorded is still being written and is left alone.
    """
    for stage in sorted(Path(directory).glob(f"{STAGE_PREFIX}*")):
        if not stage.is_dir() or stage.is_symlink():
            continue
        if (stage / RECORD).is_file():
            roll_forward(stage)
            continue
        owner = stage.name[len(STAGE_PREFIX):].split("-", 1)[0]
        if not (owner.isdigit() and int(owner) != os.getpid() and pid_alive(int(owner))):
            shutil.rmtree(stage, ignore_errors=True)


def pending(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds a stage (a commit in progress, or one a killed process left)."""
    return any(Path(directory).glob(f"{STAGE_PREFIX}*"))


def _steps(stage: Path) -> list[tuple[str | None, str]]:
    """The record's steps, every name a plain file name (a tampered record is refused)."""
    raw = read_bounded(stage / RECORD, MAX_RECORD_BYTES)
    try:
        steps = json.loads(raw)["steps"] if raw is not None else None
        out = [(None if s is None else _plain(s), _plain(t)) for s, t in steps]
    except (ValueError, TypeError, KeyError, AttributeError, CommitError):
        raise CommitError(f"{stage / RECORD} is not a commit record (edited?); remove {stage} and rerun "
                          "the command that wrote it") from None
    return out


def _plain(name: object) -> str:
    """``name`` if it is a plain file name (no directory part, not hidden), else CommitError."""
    if not isinstance(name, str) or not name or "/" in name or "\0" in name or name.startswith("."):
        raise CommitError(f"not a plain file name: {name!r}")
    return name
