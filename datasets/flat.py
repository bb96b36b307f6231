"""The ``flat`` export: a version's rows as one plain Parquet file, for any tool that reads Parquet.

The store keeps a version as content-addressed files listed by a manifest (several files, shared with
its parents); ``flat`` writes the rows of the version (or of some episodes) as they are read, in
(episode, step) order, into a single file: the store's Arrow schema and values unchanged (physical
states, not normalized), the version id and its provenance (JSON) in the file's key-value metadata
(``safelane.dataset_id``, ``safelane.provenance``). Written beside ``out`` and renamed into place.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow.parquet as pq

from safelane.core.fileio import replace_atomically

if TYPE_CHECKING:  # pragma: no cover - typing only
    from .store import DatasetStore


def export_flat(store: DatasetStore, text: str, out: str | Path, episodes: list[int] | None = None
                ) -> tuple[str, int]:
    """Write the version ``text`` (or ``episodes`` of it) to the Parquet file ``out``; id and rows."""
    version = store.version(text)
    table = store.read_table(version, episodes=episodes)
    meta = dict(table.schema.metadata or {})
    meta[b"safelane.dataset_id"] = str(version.ident).encode()
    provenance = json.dumps(version.manifest.provenance, sort_keys=True, default=str)
    meta[b"safelane.provenance"] = provenance.encode()
    table = table.replace_schema_metadata(meta)
    replace_atomically(Path(out), lambda tmp: pq.write_table(table, tmp, compression="zstd"))
    return str(version.ident), table.num_rows
