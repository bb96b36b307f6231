"""Reading a version: its episode index, its files verified against their digests, tables and arrays."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from safelane.core.definitions import STATE_DIM
from safelane.core.fileio import sha256_file

from .episodes import (
    SOURCE_COLUMNS,
    empty_version_index,
    index_of,
    index_problems,
    with_file_column,
)
from .errors import StoreError
from .ids import DatasetId
from .schema import (
    COUNTERFACTUAL_COLUMNS,
    N_CANDIDATES,
    ORACLE_COLUMNS,
    RAGGED_COLUMNS,
    VECTOR_COLUMNS,
    groups_of,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass
from .manifest import FileEntry, Version
from .parquet_io import _check_claimed_size, _read_episodes, arrow_schema, rollout_schema_of, upgrade_table


class Reading:
    """Reads of versions (mixed into :class:`~.store.DatasetStore`)."""

    def episodes(self, text: str | DatasetId | Version) -> pa.Table:
        """The version's episode index (:data:`.episodes.VERSION_SCHEMA`), one row per episode.

        Each file's index is checked against its sha256 and the rows and episodes of its entry; a file
        without one has its index computed from its data (hash verified).
        """
        version = self.version(text)
        parts = [with_file_column(self.file_index(version.ident, entry), i)
                 for i, entry in enumerate(version.manifest.files)]
        return pa.concat_tables(parts) if parts else empty_version_index()

    def file_index(self, ident: DatasetId, entry: FileEntry) -> pa.Table:
        """The episode index of one data file of ``ident`` (read and verified, or computed)."""
        where = f"{ident}: the episode index of {entry.path}"
        path = self.index_path(ident.name, entry)
        if path is None:
            return index_of(self.read_file(ident, entry).select(list(SOURCE_COLUMNS)))
        data = self.read_bytes(path)
        if hashlib.sha256(data).hexdigest() != entry.index_sha256:
            raise StoreError(f"{where} does not match its sha256 (corrupt or tampered); run "
                             "`datasets validate`")
        try:
            with pq.ParquetFile(pa.BufferReader(data)) as parquet:
                _check_claimed_size(parquet, len(data), where)
                index = parquet.read()
        except StoreError:
            raise
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise StoreError(f"{where} is not a readable Parquet file ({exc})") from None
        problems = index_problems(index, entry.rows, entry.episodes)
        if problems:
            raise StoreError(f"{where}: {problems[0]}; run `datasets validate`")
        return index

    def read_file(self, ident: DatasetId, entry: FileEntry) -> pa.Table:
        """One data file of ``ident`` as a table of the rollout schema (its sha256 checked first)."""
        return self.parse_file(self._verified(ident, entry), f"{ident}: {entry.path}")

    def holds(self, path: str, digest: str) -> bool:
        """Whether a store file exists with bytes of sha256 ``digest`` (a local one's time then renewed).

        A file with the right name and the wrong bytes (corrupt, truncated, tampered) is not trusted:
        the caller writes it again.
        """
        if not self.local:
            try:
                return self._exists(path) and hashlib.sha256(self.read_bytes(path)).hexdigest() == digest
            except StoreError:
                return False
        if not Path(path).is_file() or os.path.islink(path):
            return False
        try:
            if sha256_file(path) != digest:
                return False
            os.utime(path)  # counts as just written (gc's grace period)
        except OSError:
            return False
        return True

    def _verified(self, ident: DatasetId, entry: FileEntry) -> pa.Buffer:
        """The bytes of a data file, checked against its sha256."""
        data = self.read_bytes(self.file_path(ident.name, entry))
        if hashlib.sha256(data).hexdigest() != entry.sha256:
            raise StoreError(f"{ident}: {entry.path} does not match its sha256 (corrupt or "
                             "tampered); run `datasets validate`")
        return data

    def read_table(self, text: str | DatasetId | Version, verify: bool = True,
                   episodes: list[int] | None = None) -> pa.Table:
        """The version (or the rows of some of its episodes) as one Arrow table, hashes verified first.

        Each data file's episode index is read and verified as well (its sha256, rows and episodes).
        With ``episodes``, files whose episode index holds none of them are not read, and only the
        row groups whose ``episode_id`` statistics can hold a wanted id are decoded (collect writes
        whole episodes per row group), then rows are filtered; a wanted
        id the version lacks is a StoreError.
        """
        version = self.version(text)
        ident = version.ident
        wanted = None if episodes is None else sorted({int(e) for e in episodes})
        tables = []
        for entry in version.manifest.files:
            # Every file's index is verified too, wanted or not: a version `validate` calls broken is
            # not read as if it were whole.
            index = self.file_index(ident, entry) if entry.index_sha256 is not None and verify else None
            if wanted is not None and index is not None and not np.isin(
                    index.column("episode_id").to_numpy(), wanted).any():
                continue  # its index says it holds none of them: not read at all
            data = self._verified(ident, entry) if verify else \
                self.read_bytes(self.file_path(ident.name, entry))
            tables.append(self.parse_file(data, f"{ident}: {entry.path}", wanted))
        if len({groups_of(t.schema.names) for t in tables}) > 1:
            raise StoreError(f"{ident} mixes files with and without optional columns "
                             f"({', '.join(sorted({g for t in tables for g in groups_of(t.schema.names)}))})")
        table = pa.concat_tables(tables) if tables else arrow_schema().empty_table()
        if wanted is not None:
            missing = sorted(set(wanted) - set(table.column("episode_id").to_pylist()))
            if missing:
                raise StoreError(f"{ident} has no episode {missing[0]}")
        return table

    def read_arrays(self, text: str | DatasetId | Version, columns: tuple[str, ...]
                    ) -> dict[str, np.ndarray]:
        """Chosen columns of a version as numpy arrays (``state``/``next_state`` as ``(N, 20)`` float32)."""
        table = self.read_table(text).select(list(columns))
        out = {}
        for name in columns:
            col = table.column(name).combine_chunks()
            if name in VECTOR_COLUMNS:
                out[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(-1, STATE_DIM)
            elif name in ORACLE_COLUMNS[1:]:  # one length per version (the oracle's horizon)
                lengths = np.unique(col.value_lengths().to_numpy(zero_copy_only=False))
                if len(lengths) > 1:
                    raise StoreError(f"{text}: rows of {name} differ in length ({lengths.tolist()}); "
                                     "run `datasets validate`")
                out[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), -1)
            elif name in COUNTERFACTUAL_COLUMNS:  # fixed-size lists of one length per candidate
                out[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), N_CANDIDATES)
            elif name in RAGGED_COLUMNS:
                raise StoreError(f"read_arrays does not return ragged column {name!r}; use read_table")
            else:
                out[name] = col.to_numpy(zero_copy_only=False)
        return out

    def parse_file(self, data: pa.Buffer | bytes, where: str, episodes: list[int] | None = None
                   ) -> pa.Table:
        """Decode the bytes of one data file; StoreError unless it is Parquet with the rollout schema.

        With ``episodes``, only the rows of those episode ids (see :meth:`read_table`).
        """
        # Arrow's pool threads can release their last reference to the source after the read has
        # returned. Were it a buffer of Python memory, that release would need the GIL, and during
        # interpreter shutdown the GIL request ends the thread with pthread_exit through C++ frames:
        # the process aborts at exit ("terminate called without an active exception", status 134;
        # see benchmarks/soak_exit.py). So `data` is Arrow-owned (:meth:`read_bytes`) and read with
        # ParquetFile, which does not run the dataset scanner.

        try:
            with pq.ParquetFile(pa.BufferReader(data)) as parquet:
                _check_claimed_size(parquet, len(data), where)
                table = parquet.read() if episodes is None else _read_episodes(parquet, episodes)

        except StoreError:
            raise
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise StoreError(f"{where}: not a readable Parquet file ({exc})") from None
        table = upgrade_table(table)
        if rollout_schema_of(table.schema) is None:
            raise StoreError(f"{where}: schema differs from the rollout schema "
                             f"(columns {', '.join(table.schema.names[:4])}, ...)")
        return table

    def read_pandas(self, text: str | DatasetId):
        """The version as a pandas DataFrame (list columns as numpy arrays)."""
        return self.read_table(text).to_pandas()

    def local_files(self, text: str | DatasetId) -> list[str]:
        """Paths of a version's files inside the store's filesystem (local paths for a local store)."""
        ident = self.resolve(text)
        return [self.file_path(ident.name, e) for e in self.manifest(ident).files]

    def files(self, text: str | DatasetId) -> list[str]:
        """A version's files as URIs any Parquet reader opens: local paths, or ``s3://bucket/key``."""
        paths = self.local_files(text)
        return paths if self.s3 is None else [f"s3://{p}" for p in paths]
