"""Versions to and from MCAP: ``datasets import-mcap`` publishes, ``datasets export-mcap`` writes.

A version is only published when its rows would pass ``datasets validate``: every episode's steps
run 0..T-1 in order, episodes are not interleaved or repeated, and each ends exactly at its last row.
An export decodes only the episodes it writes.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

from safelane.core.errors import ConfigError

from .ids import check_name
from .rollouts import frame_to_columns, statistics
from .store import DatasetStore, StoreError, arrow_table
from .validate import episode_problems

if TYPE_CHECKING:  # pragma: no cover - typing only
    import numpy as np
    import pandas as pd

    from safelane.rl.highway.config import HighwayConfig


def import_mcap_version(store: DatasetStore, name: str, path: str | Path, command: str = "") -> str:
    """Read an MCAP written by ``export-mcap`` and publish its steps as a new version of ``name``.

    The new version's provenance names the file and the source version and keeps the source's own
    provenance (policy, seed, highway, command...) under ``source_provenance``; its policy is that of
    the source where the file says, else ``imported``.
    """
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
    source = source_provenance(meta, path)
    provenance = {"command": command, "imported_from": str(path), "source_dataset": meta.get("dataset_id"),
                  "policy": source.get("policy", "imported") if source else "imported"}
    if source:
        provenance["source_provenance"] = source
        if isinstance(source.get("highway"), dict):
            provenance["highway"] = source["highway"]
    return store.publish(name, [entry], [], statistics(columns), provenance,
                         datetime.now(UTC).isoformat(timespec="seconds"))


def source_provenance(meta: dict[str, str], path: str | Path) -> dict | None:
    """The source version's provenance that an exported MCAP carries (None when it carries none)."""
    text = meta.get("provenance")
    if text is None:
        return None
    try:
        value = json.loads(text)
    except ValueError:
        value = None
    if not isinstance(value, dict):
        raise StoreError(f"{path}: the safelane metadata's provenance is not a JSON object")
    return value


def parse_start_time(text: str) -> int:
    """Nanoseconds since the Unix epoch of an ISO 8601 time (``2026-12-17T06:00:00Z``; UTC if no zone)."""
    try:
        when = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"start_time must be an ISO 8601 time such as 2026-12-17T06:00:00Z, got {text!r}") \
            from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    seconds = int(when.timestamp())
    if seconds < 0:
        raise ConfigError(f"start_time must be after 1970-01-01, got {text!r}")
    return seconds * 1_000_000_000 + when.microsecond * 1000


def export_mcap_version(store: DatasetStore, text: str, path: str | Path, episodes: list[int] | None = None,
                        start_time: str | None = None,
                        predicted: Callable[[pd.DataFrame, HighwayConfig], list[np.ndarray]] | None = None
                        ) -> tuple[str, int]:
    """Write a version (or some of its episodes) to an MCAP file for Foxglove.

    Args:
        store: the store.
        text: the version, NAME or NAME@vN.
        path: the .mcap file to write (replaced atomically).
        episodes: episode ids to write (None: all).
        start_time: ISO 8601 time of the first step (default: the version's creation time).
        predicted: makes the predictor's futures of every row (``(P, 2)`` ego-frame positions) from the
            frame and the highway; None writes no prediction channel.

    Returns:
        The resolved version id and the number of steps written.
    """
    from .mcap import ExportSettings, export_mcap

    ident = store.resolve(text)
    manifest = store.manifest(ident)
    table = store.read_table(ident, episodes=episodes)
    highway = manifest.highway()
    settings = ExportSettings(lane_width_m=highway.lane_width_m, n_lanes=highway.n_lanes,
                              start_time_ns=parse_start_time(start_time or manifest.created_at),
                              step_ns=int(round(highway.dt_s * 1e9)), provenance=manifest.provenance)
    frame = table.to_pandas()
    n = export_mcap(frame, path, str(ident), settings,
                    predicted=None if predicted is None else predicted(frame, highway))
    return str(ident), n
