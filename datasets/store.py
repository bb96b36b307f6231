"""The versioned Parquet store: the only module that imports pyarrow.

Layout under the store root (through ``pyarrow.fs``; tested on the local filesystem)::

    <name>/files/<sha256>.parquet     content-addressed data files (zstd, whole episodes per row group)
    <name>/manifests/v<N>.json        one immutable manifest per version
    <name>/tmp/                       temporary files of publishes in progress (pid in the name)

A version is published by writing its new data files first (to ``tmp``, then renamed to their
content hash), then its manifest with an exclusive create. A crash therefore leaves at most
unreferenced files, never a visible half-version, and two concurrent publishers get two distinct
version numbers. A child version lists its parent's files instead of copying them.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from safelane.rl.definitions import STATE_DIM
from safelane.rl.errors import SafelaneError

from .ids import DatasetId, check_name, parse_id
from .schema import COLUMN_ORDER, RAGGED_COLUMNS, SCALAR_COLUMNS, SCHEMA_VERSION, VECTOR_COLUMNS, major

MANIFEST_FORMAT = "1.0"
"""Version of the manifest layout; readers refuse a newer major version."""
ROW_GROUP_ROWS = 65_536
"""Target rows per Parquet row group (groups end on episode boundaries)."""


class StoreError(SafelaneError):
    """A dataset is unknown, corrupt, or the store cannot do what was asked."""


def arrow_schema() -> pa.Schema:
    """The Arrow schema of a rollout file, with the schema version in its metadata."""
    types = {name: pa.from_numpy_dtype(np.dtype(dtype)) for name, dtype in SCALAR_COLUMNS}
    types |= {name: pa.list_(pa.float32(), STATE_DIM) for name in VECTOR_COLUMNS}
    types |= {name: pa.list_(pa.float32()) for name in RAGGED_COLUMNS}
    return pa.schema([pa.field(n, types[n], nullable=False) for n in COLUMN_ORDER],
                     metadata={"safelane.schema_version": SCHEMA_VERSION})


@dataclass(frozen=True)
class FileEntry:
    """One data file of a version."""

    path: str
    """Path relative to the dataset directory (``files/<sha256>.parquet``)."""
    sha256: str
    """Hex sha256 of the file's bytes."""
    rows: int
    """Transitions in the file."""
    bytes: int
    """File size."""
    episodes: int
    """Episodes in the file."""


@dataclass(frozen=True)
class Manifest:
    """What a version is: its files, lineage, statistics and provenance."""

    format_version: str
    id: str
    created_at: str
    parents: list[str]
    files: list[FileEntry]
    rows: int
    episodes: int
    bytes: int
    schema_version: str
    statistics: dict[str, Any]
    provenance: dict[str, Any]

    def to_json(self) -> str:
        """Canonical JSON text."""
        data = dict(self.__dict__)
        data["files"] = [f.__dict__ for f in self.files]
        return json.dumps(data, indent=1, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, where: str) -> Manifest:
        """Parse and check a manifest; refuses newer major versions."""
        try:
            data = json.loads(text)
            if major(data["format_version"]) > major(MANIFEST_FORMAT):
                raise StoreError(f"{where} has manifest format {data['format_version']}; this safelane "
                                 f"reads up to {MANIFEST_FORMAT} (upgrade safelane)")
            if major(data["schema_version"]) > major(SCHEMA_VERSION):
                raise StoreError(f"{where} has row schema {data['schema_version']}; this safelane "
                                 f"reads up to {SCHEMA_VERSION} (upgrade safelane)")
            data["files"] = [FileEntry(**f) for f in data["files"]]
            return cls(**data)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            if isinstance(exc, StoreError):
                raise
            raise StoreError(f"{where} is not a valid manifest ({exc})") from None


class DatasetStore:
    """A store of versioned rollout datasets rooted at a local path or a ``pyarrow.fs`` URI."""

    def __init__(self, root: str | os.PathLike) -> None:
        root = str(root)
        if "://" in root:
            self.fs, self.root = pafs.FileSystem.from_uri(root)
        else:
            self.fs, self.root = pafs.LocalFileSystem(), str(Path(root).resolve())

    # --- paths ---------------------------------------------------------------------------------
    def _dir(self, name: str) -> str:
        return f"{self.root}/{check_name(name)}"

    def _exists(self, path: str) -> bool:
        return self.fs.get_file_info(path).type != pafs.FileType.NotFound

    def names(self) -> list[str]:
        """Dataset names in the store."""
        if not self._exists(self.root):
            return []
        infos = self.fs.get_file_info(pafs.FileSelector(self.root))
        return sorted(i.base_name for i in infos if i.type == pafs.FileType.Directory
                      and self._exists(f"{i.path}/manifests"))

    def versions(self, name: str) -> list[int]:
        """Published version numbers of ``name``, ascending."""
        path = f"{self._dir(name)}/manifests"
        if not self._exists(path):
            return []
        out = []
        for info in self.fs.get_file_info(pafs.FileSelector(path)):
            stem = info.base_name.removesuffix(".json")
            if info.base_name.endswith(".json") and stem[:1] == "v" and stem[1:].isdigit():
                out.append(int(stem[1:]))
        return sorted(out)

    def resolve(self, text: str | DatasetId) -> DatasetId:
        """The concrete ``name@vN`` of an id (bare names resolve to the latest version)."""
        ident = parse_id(text) if isinstance(text, str) else text
        versions = self.versions(ident.name)
        if not versions:
            raise StoreError(f"unknown dataset {ident.name!r} in store {self.root}")
        if ident.version is None:
            return DatasetId(ident.name, versions[-1])
        if ident.version not in versions:
            raise StoreError(f"unknown version {ident} (versions of {ident.name}: "
                             f"{', '.join(f'v{v}' for v in versions)})")
        return ident

    def manifest(self, text: str | DatasetId) -> Manifest:
        """The manifest of a version."""
        ident = self.resolve(text)
        path = f"{self._dir(ident.name)}/manifests/v{ident.version}.json"
        with self.fs.open_input_stream(path) as fh:
            return Manifest.from_json(fh.read().decode(), str(ident))

    def file_path(self, name: str, entry: FileEntry) -> str:
        """Absolute path of a data file (checked to stay inside the dataset directory)."""
        rel = Path(entry.path)
        if rel.is_absolute() or ".." in rel.parts or rel.parts[:1] != ("files",):
            raise StoreError(f"manifest of {name} names a file outside the dataset: {entry.path!r}")
        return f"{self._dir(name)}/{entry.path}"

    # --- reading -------------------------------------------------------------------------------
    def read_table(self, text: str | DatasetId, verify: bool = True) -> pa.Table:
        """The whole version as one Arrow table (file hashes verified first)."""
        ident = self.resolve(text)
        manifest = self.manifest(ident)
        tables = []
        for entry in manifest.files:
            data = self.read_bytes(self.file_path(ident.name, entry))
            if verify and hashlib.sha256(data).hexdigest() != entry.sha256:
                raise StoreError(f"{ident}: {entry.path} does not match its sha256 (corrupt or "
                                 "tampered); run `datasets validate`")
            tables.append(self.parse_file(data, f"{ident}: {entry.path}"))
        if not tables:
            return arrow_schema().empty_table()
        return pa.concat_tables(tables)

    def read_arrays(self, text: str | DatasetId, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Chosen columns of a version as numpy arrays (``obs``/``next_obs`` as ``(N, 20)`` float32)."""
        table = self.read_table(text).select(list(columns))
        out = {}
        for name in columns:
            col = table.column(name).combine_chunks()
            if name in VECTOR_COLUMNS:
                out[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(-1, STATE_DIM)
            elif name in RAGGED_COLUMNS:
                raise StoreError(f"read_arrays does not return ragged column {name!r}; use read_table")
            else:
                out[name] = col.to_numpy(zero_copy_only=False)
        return out

    def parse_file(self, data: bytes, where: str) -> pa.Table:
        """Decode the bytes of one data file; StoreError if they are not readable Parquet."""
        try:
            return pq.read_table(pa.BufferReader(data))
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise StoreError(f"{where}: not a readable Parquet file ({exc})") from None

    def read_pandas(self, text: str | DatasetId):
        """The version as a pandas DataFrame (list columns as numpy arrays)."""
        return self.read_table(text).to_pandas()

    def local_files(self, text: str | DatasetId) -> list[str]:
        """Paths of a version's files, for DuckDB, polars or any Parquet reader."""
        ident = self.resolve(text)
        return [self.file_path(ident.name, e) for e in self.manifest(ident).files]

    def read_bytes(self, path: str) -> bytes:
        """The bytes of a store file."""
        try:
            with self.fs.open_input_stream(path) as fh:
                return fh.read()
        except FileNotFoundError:
            raise StoreError(f"data file {path} is missing") from None

    # --- publishing ----------------------------------------------------------------------------
    def write_file(self, name: str, columns: dict[str, np.ndarray | list], episode_bounds: list[int]
                   ) -> FileEntry:
        """Write one Parquet data file (content-addressed) and return its entry.

        ``episode_bounds`` are the row indices where episodes start, plus the row count at the end;
        row groups are cut at those boundaries.
        """
        directory = self._dir(name)
        for sub in ("files", "tmp", "manifests"):
            self.fs.create_dir(f"{directory}/{sub}", recursive=True)
        self._clean_stale_tmp(directory)
        table = pa.Table.from_pydict(_arrow_columns(columns), schema=arrow_schema())
        tmp = f"{directory}/tmp/{os.getpid()}-{os.urandom(4).hex()}.parquet"
        sink = pa.BufferOutputStream()
        # No dictionary encoding: float columns do not repeat, and without it files were both
        # smaller (136 vs 148 bytes per transition) and 1.6x faster to write.
        with pq.ParquetWriter(sink, table.schema, compression="zstd", compression_level=3,
                              use_dictionary=False, write_statistics=True) as writer:
            for lo, hi in _row_groups(episode_bounds):
                writer.write_table(table.slice(lo, hi - lo), row_group_size=hi - lo)
        data = sink.getvalue().to_pybytes()
        digest = hashlib.sha256(data).hexdigest()
        final = f"{directory}/files/{digest}.parquet"
        if not self._exists(final):
            with self.fs.open_output_stream(tmp) as fh:
                fh.write(data)
            self.fs.move(tmp, final)
        return FileEntry(f"files/{digest}.parquet", digest, table.num_rows, len(data),
                         len(episode_bounds) - 1)

    def publish(self, name: str, files: list[FileEntry], parents: list[str], statistics: dict,
                provenance: dict, created_at: str) -> str:
        """Write the manifest of a new version (exclusive create); returns its id ``name@vN``."""
        directory = self._dir(name)
        inherited: list[FileEntry] = []
        for parent in parents:
            pm = self.manifest(parent)
            if parse_id(pm.id).name != name:
                raise StoreError(f"parent {parent} belongs to another dataset than {name}")
            inherited += pm.files
        all_files = inherited + files
        for _ in range(1000):
            version = (self.versions(name) or [0])[-1] + 1
            manifest = Manifest(MANIFEST_FORMAT, f"{name}@v{version}", created_at,
                                [str(self.resolve(p)) for p in parents], all_files,
                                sum(f.rows for f in all_files), sum(f.episodes for f in all_files),
                                sum(f.bytes for f in all_files), SCHEMA_VERSION, statistics,
                                provenance)
            if self._create_exclusive(f"{directory}/manifests/v{version}.json", manifest.to_json()):
                return manifest.id
        raise StoreError(f"could not allocate a version of {name} (too much contention)")

    def _create_exclusive(self, path: str, text: str) -> bool:
        """Create ``path`` with ``text`` unless it exists; False if another writer got there first."""
        if not isinstance(self.fs, pafs.LocalFileSystem):
            raise StoreError("publishing needs exclusive create, implemented for local stores only")
        tmp = f"{Path(path).parent.parent}/tmp/{os.getpid()}-{os.urandom(4).hex()}.json"
        Path(tmp).write_text(text)
        try:
            os.link(tmp, path)  # atomic, and fails if the version exists
            return True
        except FileExistsError:
            return False
        finally:
            Path(tmp).unlink(missing_ok=True)

    def _clean_stale_tmp(self, directory: str) -> None:
        """Remove temporaries of publishers that are no longer running (crashed or killed)."""
        tmp_dir = f"{directory}/tmp"
        for info in self.fs.get_file_info(pafs.FileSelector(tmp_dir)):
            pid = info.base_name.split("-", 1)[0]
            if pid.isdigit() and not _pid_alive(int(pid)):
                self.fs.delete_file(info.path)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _row_groups(bounds: list[int]) -> list[tuple[int, int]]:
    """Group consecutive whole episodes into row groups of about ROW_GROUP_ROWS rows."""
    groups, start = [], bounds[0]
    for b in bounds[1:]:
        if b - start >= ROW_GROUP_ROWS:
            groups.append((start, b))
            start = b
    if bounds[-1] > start:
        groups.append((start, bounds[-1]))
    return groups


def _arrow_columns(columns: dict) -> dict[str, pa.Array]:
    out = {}
    for name, dtype in SCALAR_COLUMNS:
        out[name] = pa.array(np.asarray(columns[name], dtype=dtype))
    for name in VECTOR_COLUMNS:
        flat = np.ascontiguousarray(columns[name], dtype=np.float32).reshape(-1)
        out[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat), STATE_DIM)
    for name in RAGGED_COLUMNS:
        values, offsets = columns[name]
        out[name] = pa.ListArray.from_arrays(pa.array(np.asarray(offsets, dtype=np.int32)),
                                             pa.array(np.asarray(values, dtype=np.float32)))
    return out
