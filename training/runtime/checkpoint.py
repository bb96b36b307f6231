"""Crash-safe checkpoints: arrays in a safetensors file, state and integrity in a JSON pointer.

A checkpoint is ``<stem>-<n>.safetensors`` (every array; loading never unpickles) plus
``<stem>.json`` (format version, the file's name, its sha256 and size, and JSON state). The JSON is
replaced atomically *after* the new arrays are on disk, and older array files are removed only
then, so an interruption at any point leaves the previous checkpoint whole. Loading verifies the
sha256 before reading a byte of the arrays.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from safelane.core.checks import check_range
from safelane.core.errors import SafelaneError
from safelane.core.fileio import (
    remove_stale_temporaries,
    replace_atomically,
    sha256_file,
    write_text_atomic,
)
from safelane.core.records import parse_record, read_json_file

if TYPE_CHECKING:  # pragma: no cover - typing only
    import numpy as np

FORMAT_VERSION = 1
"""Version of the checkpoint layout; a newer one is refused."""


class CheckpointError(SafelaneError):
    """A checkpoint is missing, tampered with, truncated or from an incompatible run."""


@dataclass(frozen=True)
class CheckpointPointer:
    """The JSON pointer ``<stem>.json`` of a checkpoint."""

    format_version: int
    """Layout version (:data:`FORMAT_VERSION`)."""
    arrays: str
    """File name of the arrays, ``<stem>-<n>.safetensors``, in the same directory."""
    sha256: str
    """Hex sha256 of the arrays file."""
    bytes: int
    """Its size."""
    state: dict[str, Any]
    """The caller's JSON state (validated by the caller)."""

    def __post_init__(self) -> None:
        check_range("format_version", self.format_version, at_least=1, error=CheckpointError)
        if not re.fullmatch(r"[0-9a-f]{64}", self.sha256):
            raise CheckpointError("sha256 must be 64 lowercase hex digits")
        check_range("bytes", self.bytes, at_least=0, error=CheckpointError)


def save_checkpoint(directory: Path, stem: str, arrays: dict[str, np.ndarray], state: dict[str, Any],
                    counter: int) -> Path:
    """Write a new checkpoint and retire the previous one; returns the arrays' path."""
    import numpy as np
    from safetensors.numpy import save_file

    directory = Path(directory)
    name = f"{stem}-{counter}.safetensors"
    replace_atomically(directory / name,
                       lambda tmp: save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, tmp))
    meta = {"format_version": FORMAT_VERSION, "arrays": name, "sha256": sha256_file(directory / name),
            "bytes": (directory / name).stat().st_size, "state": state}
    write_text_atomic(directory / f"{stem}.json", json.dumps(meta, indent=1))
    for old in directory.glob(f"{stem}-*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)
    remove_stale_temporaries(directory, f".{stem}-")  # left by an earlier crash
    return directory / name


def has_checkpoint(directory: Path, stem: str) -> bool:
    """Whether ``directory`` holds a checkpoint pointer (valid or not)."""
    return (Path(directory) / f"{stem}.json").exists()


def read_pointer(directory: Path, stem: str) -> CheckpointPointer:
    """The checkpoint's JSON pointer, parsed and checked (its arrays are not read)."""
    meta_path = Path(directory) / f"{stem}.json"
    if not meta_path.exists():
        raise CheckpointError(f"no checkpoint in {directory} ({meta_path.name} is missing)")
    return parse_record(CheckpointPointer, read_json_file(meta_path, CheckpointError, "checkpoint"),
                        str(meta_path), CheckpointError)


def load_checkpoint(directory: Path, stem: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Verify and read a checkpoint written by :func:`save_checkpoint`; returns (arrays, state)."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    directory = Path(directory)
    meta_path = directory / f"{stem}.json"
    meta = read_pointer(directory, stem)
    if meta.format_version > FORMAT_VERSION:
        raise CheckpointError(f"{meta_path} has format version {meta.format_version}; this safelane "
                              f"reads up to {FORMAT_VERSION} (upgrade safelane)")
    name = meta.arrays
    if Path(name).name != name or not name.startswith(f"{stem}-") or not name.endswith(".safetensors"):
        raise CheckpointError(f"{meta_path} names an array file outside its checkpoint: {name!r}")
    path = directory / name
    if not path.is_file():
        raise CheckpointError(f"checkpoint arrays {path} are missing")
    if path.stat().st_size != meta.bytes or sha256_file(path) != meta.sha256:
        raise CheckpointError(f"checkpoint {path} does not match its recorded size and sha256 "
                              "(tampered with or truncated)")
    try:
        arrays = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
    return arrays, meta.state


def checkpoint_sha256(directory: Path, stem: str) -> str:
    """The recorded sha256 of a checkpoint's arrays (the pointer validated, the arrays not re-read)."""
    meta_path = Path(directory) / f"{stem}.json"
    meta = parse_record(CheckpointPointer, read_json_file(meta_path, CheckpointError, "checkpoint"),
                        str(meta_path), CheckpointError)
    return meta.sha256
