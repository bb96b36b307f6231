"""The versioned Parquet store: :class:`DatasetStore`, composed of parts with one job each.

Layout under the store root, a local directory or ``s3://bucket/prefix`` (through ``pyarrow.fs``)::

    <name>/files/<sha256>.parquet     content-addressed data files (zstd, whole episodes per row group)
    <name>/index/<sha256>.parquet     the episode index of a data file (:mod:`.episodes`)
    <name>/manifests/v<N>.json        one immutable manifest per version
    <name>/README-v<N>.md             its dataset card, and croissant-v<N>.json (:mod:`.card`)
    <name>/tmp/                       temporary files of local publishes in progress (pid in the name)

A version is published by writing its new data files first (locally to ``tmp``, then renamed to their
content hash; on S3 straight to their content-addressed key, a PUT being atomic), then its manifest
with an exclusive create (a hard link locally, a conditional PUT on S3). A crash therefore leaves at
most unreferenced files, never a visible half-version, and two concurrent publishers, on one host or
on several, get two distinct version numbers. A child version lists its parent's files instead of
copying them.

The parts: :mod:`.backend` (local or object-store I/O), :mod:`.catalog` (names, versions, manifests,
lineage), :mod:`.reading` (verified reads), :mod:`.publish` (files and manifests, behind the intents of
:mod:`.intents`), :mod:`.cards` (the card and Croissant files); the on-disk records in :mod:`.manifest`
and the Parquet layer in :mod:`.parquet_io`. The names this module has always exported are imported
here, so ``from safelane.datasets.store import ...`` is unchanged, but for opening a store by its
root: ``open_store`` and ``store_root`` are in :mod:`.opening` (light: commands import it at the top).
"""

from __future__ import annotations

from .backend import StoreBackend
from .cards import Cards
from .catalog import Catalog
from .errors import StoreError
from .manifest import MANIFEST_FORMAT, FileEntry, Manifest, Version
from .parquet_io import (
    PARQUET_MAX_EXPANSION,
    PARQUET_SLACK_BYTES,
    PARQUET_SLACK_VALUES,
    ROW_GROUP_ROWS,
    arrow_schema,
    arrow_table,
    index_bytes,
    rollout_schema_of,
    upgrade_table,
)
from .publish import Publishing
from .reading import Reading

__all__ = ["MANIFEST_FORMAT", "PARQUET_MAX_EXPANSION", "PARQUET_SLACK_BYTES",
           "PARQUET_SLACK_VALUES", "ROW_GROUP_ROWS", "DatasetStore", "FileEntry", "Manifest", "StoreError",
           "Version", "arrow_schema", "arrow_table", "index_bytes", "rollout_schema_of", "upgrade_table"]


class DatasetStore(Catalog, Reading, Publishing, Cards, StoreBackend):
    """A store of versioned rollout datasets rooted at a local path or a ``pyarrow.fs`` URI.

    Its methods come from its parts (module docstring); what ``datasets gc`` needs of publishes in
    progress (intents, files set aside) from :class:`.intents.PublishIntents`, through
    :class:`.publish.Publishing`.
    """
