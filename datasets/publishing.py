"""Publishing rollouts that did not come from ``collect`` (``datasets import-mcap``), checked first.

A version is only published when its rows would pass ``datasets validate``: every episode's steps
run 0..T-1 in order, episodes are not interleaved or repeated, and each ends exactly at its last row.
"""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

from .ids import check_name
from .rollouts import frame_to_columns, statistics
from .store import DatasetStore, StoreError, arrow_table
from .validate import episode_problems


def import_mcap_version(store: DatasetStore, name: str, path: str | Path, command: str = "") -> str:
    """Read an MCAP written by ``export-mcap`` and publish its steps as a new version of ``name``."""
    from .mcap import import_mcap

    check_name(name)
    frame, meta = import_mcap(path)
    if frame.empty:
        raise StoreError(f"{path} holds no steps")
    columns, bounds = frame_to_columns(frame)
    problems = episode_problems(str(path), arrow_table(columns), set())
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise StoreError(f"refusing to publish: {problems[0]}{more}")
    entry = store.write_file(name, columns, bounds)
    provenance = {"command": command, "imported_from": str(path), "source_dataset": meta.get("dataset_id"),
                  "policy": "imported"}
    return store.publish(name, [entry], [], statistics(columns), provenance,
                         datetime.now(UTC).isoformat(timespec="seconds"))
