"""Crash-safe checkpoints: arrays in a safetensors file, state and integrity in a JSON pointer.

A checkpoint is ``<stem>-<n>.safetensors`` (every array; loading never unpickles) plus
``<stem>.json`` (format version, the file's name, its sha256 and size, and JSON state). The JSON is
replaced atomically *after* the new arrays are on disk, and older array files are removed only
then, so an interruption at any point leaves the previous checkpoint whole. Loading verifies the
sha256 before reading a byte of the arrays.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from safelane.rl.errors import SafelaneError
from safelane.rl.fileio import replace_atomically, sha256_file, write_text_atomic

FORMAT_VERSION = 1
"""Version of the checkpoint layout; a newer one is refused."""


class CheckpointError(SafelaneError):
    """A checkpoint is missing, tampered with, truncated or from an incompatible run."""


def save_checkpoint(directory: Path, stem: str, arrays: dict[str, np.ndarray], state: dict[str, Any],
                    counter: int) -> Path:
    """Write a new checkpoint and retire the previous one; returns the arrays' path."""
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
    for stale in directory.glob(f".{stem}-*.safetensors*.tmp"):  # left by an earlier crash
        stale.unlink(missing_ok=True)
    return directory / name


def load_checkpoint(directory: Path, stem: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Verify and read a checkpoint written by :func:`save_checkpoint`; returns (arrays, state)."""
    directory = Path(directory)
    meta_path = directory / f"{stem}.json"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"no checkpoint in {directory} ({meta_path.name} is missing)") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise CheckpointError(f"{meta_path} is not valid JSON (truncated or edited)") from None
    if not isinstance(meta, dict) or not {"format_version", "arrays", "sha256", "state"} <= set(meta):
        raise CheckpointError(f"{meta_path} is not a safelane checkpoint")
    if meta["format_version"] > FORMAT_VERSION:
        raise CheckpointError(f"{meta_path} has format version {meta['format_version']}; this safelane "
                              f"reads up to {FORMAT_VERSION} (upgrade safelane)")
    name = str(meta["arrays"])
    if Path(name).name != name:
        raise CheckpointError(f"{meta_path} names an array file outside its directory")
    path = directory / name
    if not path.is_file():
        raise CheckpointError(f"checkpoint arrays {path} are missing")
    if sha256_file(path) != meta["sha256"]:
        raise CheckpointError(f"checkpoint {path} does not match its recorded sha256 "
                              "(tampered with or truncated)")
    try:
        arrays = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
    return arrays, meta["state"]
