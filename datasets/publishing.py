"""Versions to and from MCAP: ``datasets import-mcap`` publishes, ``datasets export-mcap`` writes.

A version is only published when its rows would pass ``datasets validate``: every episode's steps
run 0..T-1 in order, episodes are not interleaved or repeated, and each ends exactly at its last row.
An export decodes only the episodes it writes.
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


def export_mcap_version(store: DatasetStore, text: str, path: str | Path,
                        episodes: list[int] | None = None) -> tuple[str, int]:
    """Write a version (or some of its episodes) to an MCAP file for Foxglove.

    Args:
        store: the store.
        text: the version, NAME or NAME@vN.
        path: the .mcap file to write (replaced atomically).
        episodes: episode ids to write (None: all).

    Returns:
        The resolved version id and the number of steps written.
    """
    from safelane.rl.highway.config import HighwayConfig

    from .mcap import export_mcap

    ident = store.resolve(text)
    table = store.read_table(ident, episodes=episodes)
    highway = HighwayConfig.from_dict(store.manifest(ident).provenance.get("highway", {}),
                                      f"{ident} provenance highway")
    n = export_mcap(table.to_pandas(), path, str(ident), lane_width_m=highway.lane_width_m,
                    n_lanes=highway.n_lanes)
    return str(ident), n
