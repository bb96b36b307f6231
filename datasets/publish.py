"""Publishing a version: its data files by content hash, then its manifest by an exclusive create."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from safelane.core.errors import first_line
from safelane.core.failpoints import crash_point

from .episodes import (
    SOURCE_COLUMNS,
    index_of,
)
from .errors import StoreError
from .ids import check_name, parse_id
from .intents import PublishIntents
from .schema import (
    SCHEMA_VERSION,
    groups_of,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass
from .manifest import MANIFEST_FORMAT, FileEntry, Manifest
from .parquet_io import _row_groups, arrow_schema, arrow_table, index_bytes


class Publishing(PublishIntents):
    """Writes of files and manifests, behind the intents of publishes in progress.

    Mixed into :class:`~.store.DatasetStore`.
    """

    def share_file(self, source: str, name: str, entry: FileEntry) -> None:
        """Make a data file of dataset ``source`` (and its episode index) one of dataset ``name``'s too.

        Nothing is copied within a dataset; into another, a local store hard-links the file (copying
        it only across filesystems) and S3 copies it server-side. The source file is taken as
        verified: the caller has read it. A file already at the destination is kept only if its bytes
        match their sha256, else replaced. This publish's intent (:mod:`.intents`) is left first, so
        ``datasets gc`` leaves the new link alone although it has its source's old time.
        """
        paths = [(self.file_path(source, entry), self.file_path(name, entry), entry.sha256)]
        if entry.index_sha256 is not None:
            paths.append((self.index_path(source, entry), self.index_path(name, entry), entry.index_sha256))
        if source == name:
            return
        self._local_dirs(name, "files", "index", "tmp", "manifests")
        self.begin_publish(name)
        for src, dst, digest in paths:
            if self.local and self.holds(dst, digest):
                continue
            if self.local:
                self._link_or_copy(src, dst)
            else:
                try:
                    self.io.copy_file(src, dst)
                except OSError as exc:
                    raise StoreError(f"store {self.uri}: cannot copy {src} ({first_line(exc)})") from None
        crash_point("store:file-shared")

    def write_file(self, name: str, columns: dict[str, np.ndarray | list], episode_bounds: list[int]
                   ) -> FileEntry:
        """Write one Parquet data file (content-addressed) and its episode index; return its entry.

        ``episode_bounds`` are the row indices where episodes start, plus the row count at the end;
        row groups are cut at those boundaries.
        """
        return self.write_table(name, arrow_table(columns), episode_bounds)

    def write_table(self, name: str, table: pa.Table, episode_bounds: list[int]) -> FileEntry:
        """:meth:`write_file` of a table of the rollout schema (as :meth:`read_table` returns)."""
        self._local_dirs(name, "files", "index", "tmp", "manifests")
        if self.local:
            self._clean_stale_tmp(self._dir(name))
        schema = arrow_schema(*groups_of(table.schema.names))
        table = table.select(schema.names).cast(schema)
        sink = pa.BufferOutputStream()
        # No dictionary encoding: float columns do not repeat, and without it files were both
        # smaller (136 vs 148 bytes per transition) and 1.6x faster to write.
        with pq.ParquetWriter(sink, table.schema, compression="zstd", compression_level=3,
                              use_dictionary=False, write_statistics=True) as writer:
            for lo, hi in _row_groups(episode_bounds):
                writer.write_table(table.slice(lo, hi - lo), row_group_size=hi - lo)
        data = sink.getvalue().to_pybytes()
        digest = hashlib.sha256(data).hexdigest()
        index = index_bytes(index_of(table.select(list(SOURCE_COLUMNS))))
        entry = FileEntry(f"files/{digest}.parquet", digest, table.num_rows, len(data),
                          len(episode_bounds) - 1, hashlib.sha256(index).hexdigest())
        self._store_file(name, entry, data)        # its name is the hash of these very bytes
        self.put_index(name, entry, index)
        crash_point("store:file-written")
        return entry

    def put_index(self, name: str, entry: FileEntry, data: bytes) -> None:
        """Store the bytes of a data file's episode index (their sha256 must be ``entry.index_sha256``)."""
        path = self.index_path(name, entry)
        if path is None or hashlib.sha256(data).hexdigest() != entry.index_sha256:
            raise StoreError(f"{name}: the bytes of the index of {entry.path} do not match its sha256")
        self._put(name, path, entry.index_sha256, data)

    def put_file(self, name: str, entry: FileEntry, data: bytes) -> None:
        """Store the bytes of a content-addressed data file (their sha256 must be ``entry.sha256``).

        A file already there with these bytes is kept and counts as just written (its modification
        time is renewed, by a fresh PUT on S3), so ``datasets gc`` leaves it to the publish that needs
        it; one with other bytes under the same name (corrupt) is replaced.
        """
        if hashlib.sha256(data).hexdigest() != entry.sha256:
            raise StoreError(f"{name}: the bytes of {entry.path} do not match its sha256")
        self._store_file(name, entry, data)

    def _store_file(self, name: str, entry: FileEntry, data: bytes) -> None:
        self._put(name, self.file_path(name, entry), entry.sha256, data)

    def _put(self, name: str, path: str, digest: str, data: bytes) -> None:
        """Write content-addressed bytes under this publish's intent, unless the right bytes are there."""
        self._local_dirs(name, Path(path).parent.name, "tmp")
        self.begin_publish(name)
        if self.local and self.holds(path, digest):
            return
        self._write_durably(path, data)

    def publish(self, name: str, files: list[FileEntry], parents: list[str], statistics: dict,
                provenance: dict, created_at: str) -> str:
        """Write the manifest of a new version (exclusive create); returns its id ``name@vN``.

        ``files`` (the new ones; the parents' are inherited) must all be in the store: a file a
        concurrent ``datasets gc`` removed is an error, before anything is committed. Once the manifest
        exists the version is published: nothing after it (its card, the intent's removal) turns into
        a failure.
        """
        check_name(name)
        resolved = [self.resolve(p) for p in parents]
        inherited: list[FileEntry] = []
        for parent in resolved:
            if parent.name != name:
                raise StoreError(f"parent {parent} belongs to another dataset than {name}")
            inherited += self.manifest(parent).files
        all_files = inherited + files

        def manifest_of(version: int) -> Manifest:
            return Manifest(MANIFEST_FORMAT, f"{name}@v{version}", created_at, [str(p) for p in resolved],
                            all_files, sum(f.rows for f in all_files), sum(f.episodes for f in all_files),
                            sum(f.bytes for f in all_files), SCHEMA_VERSION, statistics, provenance)

        crash_point("store:before-manifest")
        key = manifest_of(0).content_key()
        published = self._published_before(name, key)
        if published is not None:   # an earlier run of this publish committed it and died (or lost the reply)
            self.end_publish(name)
            self.write_card_or_warn(published)
            return published
        for _ in range(1000):
            manifest = manifest_of((self.versions(name) or [0])[-1] + 1)
            if self._commit(manifest, files):
                crash_point("store:after-manifest")
                self.write_card_or_warn(manifest.id)
                self.end_publish(name)      # last: until the card is written a rerun finds this publish
                return manifest.id
        raise StoreError(f"could not allocate a version of {name} (too much contention)")

    def commit_manifest(self, manifest: Manifest) -> bool:
        """Create the manifest of ``manifest.id`` exactly (exclusive create); False if that version exists.

        For copies between stores: the data files it names must already be in this store (checked).
        """
        created = self._commit(manifest, manifest.files)
        if created:
            self.end_publish(parse_id(manifest.id).name)
        return created

    def _commit(self, manifest: Manifest, new_files: list[FileEntry]) -> bool:
        """Check that ``new_files`` are there, record the commit in the intent, create the manifest."""
        ident = parse_id(manifest.id)
        self._local_dirs(ident.name, "manifests", "tmp")
        for entry in new_files:
            for path in filter(None, (self.file_path(ident.name, entry), self.index_path(ident.name, entry))):
                if not self._exists(path):
                    raise StoreError(f"{path} vanished before {manifest.id} was committed (a concurrent "
                                     "`datasets gc` with a short --older-than?); nothing was published: "
                                     "run the command again")
        self.mark_commit(ident.name, manifest.id, manifest.content_key())
        return self._create_exclusive(f"{self._dir(ident.name)}/manifests/v{ident.version}.json",
                                      manifest.to_json())
