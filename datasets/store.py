"""The versioned Parquet store (with a few modules beside it, the only ones that import pyarrow).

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
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from safelane.core.checks import check_fields
from safelane.core.definitions import STATE_DIM
from safelane.core.errors import SafelaneError, first_line
from safelane.core.failpoints import crash_point
from safelane.core.fileio import fsync_path, pid_alive, sha256_file
from safelane.core.records import MAX_JSON_BYTES, DuplicateKeyError, loads_json, parse_record

from .card import card_markdown, card_paths, croissant_metadata
from .episodes import (
    SOURCE_COLUMNS,
    empty_version_index,
    index_of,
    index_problems,
    index_summary,
    with_file_column,
)
from .errors import StoreError
from .ids import NAME_PATTERN, DatasetId, check_name, parse_id
from .intents import HOST_TAG, PublishIntents, owned_name
from .objectstore import BoundedFileSystem, ObjectStoreError, create_exclusive, open_root
from .schema import (
    ADDED_IN_2_2,
    COLUMN_ORDER,
    NULLABLE_COLUMNS,
    ORACLE_COLUMNS,
    RAGGED_COLUMNS,
    RENAMED_IN_2,
    SCALAR_COLUMNS,
    SCHEMA_VERSION,
    STRING_COLUMNS,
    VECTOR_COLUMNS,
    is_missing,
    major,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.rl.highway.config import HighwayConfig

MANIFEST_FORMAT = "1.0"
"""Version of the manifest layout; readers refuse a newer major version."""
ROW_GROUP_ROWS = 65_536
"""Target rows per Parquet row group (groups end on episode boundaries)."""
PARQUET_MAX_EXPANSION = 64
"""Most a store file's row groups may hold per byte of the file, in claimed uncompressed bytes and in
values (every list element counted), plus the slack below: rollout files hold about 3 bytes
and 1 value per byte, and a crafted file of a few KB that decodes to gigabytes (run-length encoded
zeros) is refused before it is decoded."""
PARQUET_SLACK_BYTES = 64 << 20
"""Claimed bytes allowed beyond :data:`PARQUET_MAX_EXPANSION` x the file's size."""
PARQUET_SLACK_VALUES = 1 << 20
"""Values allowed beyond :data:`PARQUET_MAX_EXPANSION` x the file's size (a value decodes to at most 8
bytes here, so a file decodes to at most about 512 bytes per byte plus 8 MB)."""

DEFAULT_STORE = "data"
"""Store root when neither --store nor SAFELANE_STORE is given."""


def store_root(store: str | None) -> str:
    """``store``, else $SAFELANE_STORE, else ./data."""
    return store or os.environ.get("SAFELANE_STORE") or DEFAULT_STORE


def arrow_schema(oracle: bool = False) -> pa.Schema:
    """The Arrow schema of a rollout file (with the oracle columns, if asked), versioned in its metadata."""
    types = {name: pa.from_numpy_dtype(np.dtype(dtype)) for name, dtype in SCALAR_COLUMNS}
    types |= {name: pa.list_(pa.float32(), STATE_DIM) for name in VECTOR_COLUMNS}
    types |= {name: pa.list_(pa.float32()) for name in RAGGED_COLUMNS + ORACLE_COLUMNS[1:]}
    types |= {name: pa.string() for name in STRING_COLUMNS}
    types[ORACLE_COLUMNS[0]] = pa.float32()
    names = COLUMN_ORDER + (ORACLE_COLUMNS if oracle else ())
    return pa.schema([pa.field(n, types[n], nullable=n in NULLABLE_COLUMNS) for n in names],
                     metadata={"safelane.schema_version": SCHEMA_VERSION})


def upgrade_table(table: pa.Table) -> pa.Table:
    """A table read from a file of an older schema, in the current one (as :data:`ADDED_IN_2_2` says).

    Columns of schema 1.x are renamed; the columns 2.2 added are filled from what the file holds. A
    table of the current schema (or of none) is returned as it is, for the schema check to judge.
    """
    if any(name in RENAMED_IN_2 for name in table.schema.names):  # written with schema 1.x
        table = table.rename_columns([RENAMED_IN_2.get(n, n) for n in table.schema.names])
    names = table.schema.names
    if any(name in names for name in ADDED_IN_2_2) or "rule_violation" not in names \
            or "collision" not in names:
        return table
    collision = table.column("collision").combine_chunks()
    added = {
        "cost": pc.cast(table.column("rule_violation"), pa.float32()),
        "collision_cause": pc.if_else(collision, pa.scalar("unknown"), pa.scalar("none")),
        "ego_responsible": pa.nulls(table.num_rows, pa.bool_()),
        "collision_vehicle": pa.array(np.full(table.num_rows, -1, dtype=np.int16)),
    }
    for name, column in added.items():
        table = table.append_column(pa.field(name, column.type, nullable=name in NULLABLE_COLUMNS), column)
    oracle = tuple(n for n in ORACLE_COLUMNS if n in names)
    return table.select([n for n in COLUMN_ORDER + oracle if n in table.schema.names])


def rollout_schema_of(schema: pa.Schema) -> pa.Schema | None:
    """The rollout schema ``schema`` is (without or with the oracle columns), or None."""
    for oracle in (False, True):
        if schema.equals(arrow_schema(oracle), check_metadata=False):
            return arrow_schema(oracle)
    return None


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
    index_sha256: str | None = None
    """Hex sha256 of the file's episode index ``index/<index_sha256>.parquet``; none for files
    published before the index existed (their index is computed from the file)."""

    def __post_init__(self) -> None:
        check_fields(self, ("rows", "bytes", "episodes"), at_least=0, error=StoreError)

    def record(self) -> dict[str, Any]:
        """The entry as manifest JSON (without ``index_sha256`` when it has none, as before it existed)."""
        data = dict(self.__dict__)
        if data["index_sha256"] is None:
            del data["index_sha256"]
        return data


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
        data["files"] = [f.record() for f in self.files]
        return json.dumps(data, indent=1, sort_keys=True)

    def digest(self) -> str:
        """sha256 of :meth:`to_json`: what an artifact records as the version it was fitted on."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    def content_key(self) -> str:
        """sha256 of the manifest less its id and creation time: what a publish puts in the store.

        A rerun of a publish whose outcome was lost (a killed process, an S3 reply that never came)
        makes the same key, so it finds the version it already published (:meth:`DatasetStore.publish`).
        """
        data = {k: v for k, v in json.loads(self.to_json()).items() if k not in ("id", "created_at")}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()

    def highway(self) -> HighwayConfig:
        """The simulator the version was collected on (its provenance; the defaults if it records none)."""
        from safelane.rl.highway.config import HighwayConfig

        return HighwayConfig.from_dict(self.provenance.get("highway", {}), f"{self.id} provenance highway")

    def __post_init__(self) -> None:
        for name in ("format_version", "schema_version"):
            if not re.fullmatch(r"[0-9]+\.[0-9]+", getattr(self, name)):
                raise StoreError(f"{name} must be MAJOR.MINOR, got {getattr(self, name)!r}")
        check_fields(self, ("rows", "episodes", "bytes"), at_least=0, error=StoreError)

    @classmethod
    def from_json(cls, text: str, where: str) -> Manifest:
        """Parse and check a manifest strictly; refuses newer major versions."""
        try:
            data = loads_json(text)
        except DuplicateKeyError as exc:
            raise StoreError(f"{where}: manifest has a {exc} (edited by hand?)") from None
        except (json.JSONDecodeError, RecursionError):
            raise StoreError(f"{where}: manifest is not valid JSON (truncated or edited)") from None
        if isinstance(data, dict):
            for key, newest in (("format_version", MANIFEST_FORMAT), ("schema_version", SCHEMA_VERSION)):
                value = data.get(key)
                if isinstance(value, str) and re.fullmatch(r"[0-9]+\.[0-9]+", value) \
                        and major(value) > major(newest):
                    raise StoreError(f"{where} has {key.replace('_', ' ')} {value}; this safelane "
                                     f"reads up to {newest} (upgrade safelane)")
        return parse_record(cls, data, f"{where}: manifest", StoreError)


@dataclass(frozen=True)
class Version:
    """A version resolved once: its concrete id and its manifest, read once.

    Every method of :class:`DatasetStore` that takes an id takes a ``Version`` too and then neither
    lists the dataset's versions nor reads the manifest again (each is a remote call on S3).
    """

    ident: DatasetId
    """The concrete ``name@vN``."""
    manifest: Manifest
    """Its manifest."""

    def __str__(self) -> str:
        return str(self.ident)


class DatasetStore(PublishIntents):
    """A store of versioned rollout datasets rooted at a local path or a ``pyarrow.fs`` URI.

    What ``datasets gc`` needs of publishes in progress (intents, files set aside) is inherited
    from :class:`.intents.PublishIntents`.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        try:
            self.fs, self.root, self.s3 = open_root(str(root))
        except ObjectStoreError as exc:
            raise StoreError(str(exc)) from None
        self.local = self.s3 is None
        self.io = self.fs if self.local else BoundedFileSystem(self.fs, self.uri)
        """What the store itself reads and writes through: ``fs``, each call bounded on an object store
        (:class:`~.objectstore.BoundedFileSystem`). ``fs`` is the plain ``pyarrow.fs`` filesystem, for
        readers (``pyarrow.dataset``, DuckDB, polars)."""
        self.location = self.root if self.local else str(root)
        """What opens this very store in another process: the absolute path, or the URI as given."""
        if self.s3 is not None and not self._exists(self.s3.bucket):
            raise StoreError(f"store {self.uri}: bucket {self.s3.bucket!r} does not exist (or is not visible "
                             "with these credentials)")
        if self.local:
            for part in (Path(self.root), *Path(self.root).parents):
                if part.exists():
                    if not part.is_dir():
                        raise StoreError(f"store {root}: {part} is not a directory")
                    break

    # --- paths ---------------------------------------------------------------------------------
    def _dir(self, name: str) -> str:
        return f"{self.root}/{check_name(name)}"

    def _info(self, what: str | pafs.FileSelector):
        """``fs.get_file_info`` of a path (or of a directory's entries), its errors as StoreError."""
        try:
            return self.io.get_file_info(what)
        except OSError as exc:
            raise StoreError(f"store {self.uri}: {first_line(exc)}") from None

    def _exists(self, path: str) -> bool:
        return self._info(path).type != pafs.FileType.NotFound

    def _list(self, path: str) -> list[pafs.FileInfo]:
        return self._info(pafs.FileSelector(path))

    def _local_dirs(self, name: str, *subs: str) -> None:
        """Create the dataset's ``subs`` directories on a local store (S3 has no directories)."""
        if self.local:
            for sub in subs:
                self.io.create_dir(f"{self._dir(name)}/{sub}", recursive=True)

    def _tmp_beside(self, path: str) -> str:
        """A fresh temporary in the ``tmp`` directory of the dataset holding ``path``.

        Its name starts with the writer's process id and host (``PID-HOST-RANDOM``), so only the
        host that wrote it judges whether its writer is gone (on a filesystem shared by Ray nodes).
        """
        name = owned_name(Path(path).suffix)
        dataset = Path(path).relative_to(self.root).parts[0]
        return f"{self.root}/{dataset}/tmp/{name}"

    @property
    def uri(self) -> str:
        """The root as given to readers: a local path or ``s3://bucket/prefix``."""
        return self.root if self.s3 is None else self.s3.uri

    def names(self) -> list[str]:
        """Dataset names in the store."""
        if not self._exists(self.root):
            return []
        infos = self._list(self.root)
        return sorted(i.base_name for i in infos if i.type == pafs.FileType.Directory
                      and self._exists(f"{i.path}/manifests"))

    def versions(self, name: str) -> list[int]:
        """Published version numbers of ``name``, ascending."""
        path = f"{self._dir(name)}/manifests"
        if not self._exists(path):
            return []
        out = []
        for base in self._entry_names(path):
            stem = base.removesuffix(".json")
            if base.endswith(".json") and stem[:1] == "v" and stem[1:].isdigit():
                out.append(int(stem[1:]))
        return sorted(out)

    def _entry_names(self, path: str) -> list[str]:
        """Names in a directory, of every type.

        On a local store a dangling or looping symlink is listed too (pyarrow's listing leaves it out
        or calls it missing), so a broken manifest is reported instead of vanishing.
        """
        if not self.local:
            return [info.base_name for info in self._list(path)]
        try:
            return os.listdir(path)
        except OSError as exc:
            raise StoreError(f"store {self.uri}: cannot list {path} ({exc.strerror or exc})") from None

    def _check_regular(self, path: str, what: str) -> None:
        """Refuse a local store file that is a symbolic link or lies outside the store.

        The store holds regular files only (hard links included): a symlink could point anywhere,
        and one that dangles or loops would make a version vanish from listings instead of failing.
        """
        if not self.local:
            return
        if os.path.islink(path):
            target = os.readlink(path)
            state = "does not resolve" if not os.path.exists(path) else "is not the store's own file"
            raise StoreError(f"{what} {path} is a symbolic link (to {target}, which {state}); the store "
                             "holds only regular files: replace it with the file or remove it")
        real, root = os.path.realpath(path), os.path.realpath(self.root)
        if os.path.commonpath([real, root]) != root:
            raise StoreError(f"{what} {path} resolves to {real}, outside the store {root}")

    def resolve(self, text: str | DatasetId | Version) -> DatasetId:
        """The concrete ``name@vN`` of an id (bare names resolve to the latest version)."""
        if isinstance(text, Version):
            return text.ident
        ident = parse_id(text) if isinstance(text, str) else text
        versions = self.versions(ident.name)
        if not versions:
            from safelane.core.suggest import did_you_mean

            raise StoreError(f"unknown dataset {ident.name!r} in store {self.root}"
                             f"{did_you_mean(ident.name, self.names())}")
        if ident.version is None:
            return DatasetId(ident.name, versions[-1])
        if ident.version not in versions:
            raise StoreError(f"unknown version {ident} (versions of {ident.name}: "
                             f"{', '.join(f'v{v}' for v in versions)})")
        return ident

    def version(self, text: str | DatasetId | Version) -> Version:
        """The version an id names, resolved and its manifest read (once: pass it on instead of the id)."""
        if isinstance(text, Version):
            return text
        ident = self.resolve(text)
        return Version(ident, self._read_manifest(ident))

    def manifest(self, text: str | DatasetId | Version) -> Manifest:
        """The manifest of a version (parsed and type-checked; :func:`validate` checks the rest)."""
        if isinstance(text, Version):
            return text.manifest
        return self._read_manifest(self.resolve(text))

    def _read_manifest(self, ident: DatasetId) -> Manifest:
        """The manifest file of the resolved version ``ident``, read and checked."""
        path = f"{self._dir(ident.name)}/manifests/v{ident.version}.json"
        self._check_regular(path, f"{ident}: its manifest")
        info = self._info(path)
        if info.type != pafs.FileType.File:
            raise StoreError(f"{ident}: its manifest {path} is not a file")
        if info.size > MAX_JSON_BYTES:
            raise StoreError(f"{ident}: manifest is larger than {MAX_JSON_BYTES >> 20} MiB")
        try:
            with self.io.open_input_file(path) as fh:
                text = fh.read().decode("utf-8")
        except UnicodeDecodeError:
            raise StoreError(f"{ident}: manifest is not UTF-8 text (corrupt)") from None
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"{ident}: cannot read its manifest ({exc})") from None
        return Manifest.from_json(text, str(ident))

    def lineage(self, text: str | DatasetId) -> list[str]:
        """The version and its first parents, newest first (stops at a cycle or a missing parent).

        A version derived by ``filter``/``split``/``merge``/``compact`` continues with its first source.
        """
        current = self.manifest(text)
        chain = [current.id]
        while True:
            operation = current.provenance.get("operation")
            sources = operation.get("sources") if isinstance(operation, dict) else None
            up = current.parents[0] if current.parents else \
                sources[0] if isinstance(sources, list) and sources and isinstance(sources[0], str) else None
            if up is None or up in chain:
                return chain
            try:
                current = self.manifest(up)
            except SafelaneError:
                chain.append(f"{up} (unreadable)")
                return chain
            chain.append(current.id)

    def find_published(self, name: str, key: str) -> str | None:
        """The id of the newest version of ``name`` published with provenance ``publish_key == key``."""
        for version in reversed(self.versions(name)):
            try:
                manifest = self.manifest(DatasetId(name, version))
            except SafelaneError:
                continue
            if manifest.provenance.get("publish_key") == key:
                return manifest.id
        return None

    def file_path(self, name: str, entry: FileEntry) -> str:
        """Absolute path of a data file (checked to stay inside the dataset directory)."""
        if not re.fullmatch(r"files/[0-9a-f]{64}\.parquet", entry.path):
            raise StoreError(f"manifest of {name} names a file outside the dataset's files: {entry.path!r}")
        return f"{self._dir(name)}/{entry.path}"

    def index_path(self, name: str, entry: FileEntry) -> str | None:
        """Absolute path of a data file's episode index (None if it has none)."""
        if entry.index_sha256 is None:
            return None
        if not re.fullmatch(r"[0-9a-f]{64}", entry.index_sha256):
            raise StoreError(f"manifest of {name}: index_sha256 of {entry.path} is not a sha256")
        return f"{self._dir(name)}/index/{entry.index_sha256}.parquet"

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

    def _link_or_copy(self, src: str, dst: str) -> None:
        """Hard-link ``src`` to ``dst`` (a durable copy across filesystems), its time renewed."""
        tmp = self._tmp_beside(dst)
        try:
            os.link(src, tmp)
        except OSError:     # another filesystem: a durable copy
            self._write_durably(dst, self.read_bytes(src).to_pybytes())
            return
        try:
            os.utime(tmp)   # the inode's time, which source and link share: young for gc
            os.replace(tmp, dst)
            fsync_path(Path(dst).parent)
        except OSError as exc:
            Path(tmp).unlink(missing_ok=True)
            raise StoreError(f"store {self.uri}: cannot link {dst} ({exc.strerror or exc})") from None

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

    # --- reading -------------------------------------------------------------------------------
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
        if len({ORACLE_COLUMNS[0] in t.schema.names for t in tables}) > 1:
            raise StoreError(f"{ident} mixes files with and without oracle columns")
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

    def read_bytes(self, path: str) -> pa.Buffer:
        """The bytes of a store file, in memory Arrow owns (hashable like ``bytes``: buffer protocol).

        Arrow-owned, not Python ``bytes``: a buffer wrapping Python memory must take the GIL when its
        last reference goes, and Arrow's pool threads may drop that reference late, even during
        interpreter shutdown, which aborts the process (see :meth:`parse_file`).
        """
        what = _kind_of(path)
        self._check_regular(path, what)
        try:  # a random-access file reads the whole object in one request; S3's input stream
            with self.io.open_input_file(path) as fh:  # fetches it in small ranges (40 MB: 7 s vs 0.15 s)
                return fh.read_buffer()
        except FileNotFoundError:
            raise StoreError(f"{what} {path} is missing; run `datasets validate`") from None
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"cannot read {what} {path} ({first_line(exc)})") from None

    # --- publishing ----------------------------------------------------------------------------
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
        schema = arrow_schema(ORACLE_COLUMNS[0] in table.schema.names)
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

    # --- housekeeping (gc) ----------------------------------------------------------------------
    def exists(self, path: str) -> bool:
        """Whether a path of this store's filesystem exists."""
        return self._exists(path)

    def dataset_dirs(self) -> list[str]:
        """Names of every dataset directory, with or without a published version."""
        if not self._exists(self.root):
            return []
        return sorted(i.base_name for i in self._list(self.root) if i.type == pafs.FileType.Directory
                      and NAME_PATTERN.fullmatch(i.base_name))

    def stored_files(self, name: str) -> list[tuple[str, str]]:
        """``(path, path relative to the dataset)`` of its data files, episode indexes and temporaries."""
        out = []
        for sub in ("files", "index", "tmp"):
            where = f"{self._dir(name)}/{sub}"
            if self._exists(where):
                out += [(i.path, f"{sub}/{i.base_name}") for i in self._list(where)
                        if i.type == pafs.FileType.File]
        return out

    def modified_at(self, path: str) -> float:
        """Last modification of a file, in seconds since the epoch (inf if it is gone)."""
        info = self._info(path)
        return float("inf") if info.type == pafs.FileType.NotFound else info.mtime.timestamp()

    def remove(self, path: str) -> None:
        """Delete one file (gone already is fine)."""
        try:
            self.io.delete_file(path)
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise StoreError(f"store {self.uri}: cannot delete {path} ({first_line(exc)})") from None

    def _write_durably(self, final: str, data: bytes) -> None:
        """Write ``data`` to a temporary and rename it to ``final``, fsyncing both; on S3 one PUT.

        A failure (a full disk, a read-only directory) removes the temporary and is a StoreError that
        names ``final``.
        """
        if not self.local:  # a PUT is atomic: the key holds all of the bytes or none
            try:
                with self.io.open_output_stream(final) as fh:
                    fh.write(data)
            except OSError as exc:
                raise StoreError(f"store {self.uri}: cannot write {final} ({first_line(exc)})") from None
            return
        tmp = self._tmp_beside(final)
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, final)
            fsync_path(Path(final).parent)
        except OSError as exc:
            Path(tmp).unlink(missing_ok=True)
            raise StoreError(f"cannot write {final} ({exc.strerror or first_line(exc)})") from None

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

    def _published_before(self, name: str, key: str) -> str | None:
        """The version an earlier, unfinished publish of the same content committed (None if none did).

        Every publisher records in its intent the version it is about to create and its
        :meth:`Manifest.content_key` (:meth:`mark_commit`); a publisher that died after the create, or whose
        create's reply was lost, leaves that intent behind. The version counts only if its manifest is there
        with the same content: then it is this publish, already done, and its intent is dropped.
        """
        for intent, ident, content in self.recorded_commits(name):
            if content != key:
                continue
            try:
                found = self.manifest(ident)
            except StoreError:
                continue
            if found.content_key() == key:
                self.drop_intent(intent)
                return found.id
        return None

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

    def write_card_or_warn(self, ident: str) -> None:
        """Write a just-published version's card; a failure is a warning (the version is published)."""
        try:
            self.write_card(ident)
        except (SafelaneError, OSError, pa.ArrowException) as exc:
            sys.stderr.write(f"warning: {ident} is published but its dataset card was not written "
                             f"({first_line(exc)}); run `datasets card {ident}`\n")

    def write_card(self, text: str | DatasetId) -> tuple[str, str]:
        """Write the version's dataset card and Croissant metadata (:mod:`.card`); returns their paths.

        Idempotent: the files are derived from the manifest and the episode index alone.
        """
        ident = self.resolve(text)
        manifest = self.manifest(ident)
        files = [e.path for e in manifest.files]
        summary = index_summary(self.episodes(ident))
        directory = self._dir(ident.name)
        readme = card_markdown(manifest, self.lineage(ident), summary, files)
        description = (f"{manifest.rows} transitions in {manifest.episodes} episodes of a simulated "
                       f"three-lane highway (policy {manifest.provenance.get('policy', 'unknown')}), "
                       "recorded by safelane")
        url = f"{self.uri}/{ident.name}" if self.s3 is not None else Path(self._dir(ident.name)).as_uri()
        metadata = croissant_metadata(manifest, files, url, description)
        self._local_dirs(ident.name, "tmp")
        readme_path, croissant_path = card_paths(directory, ident.version)
        self._write_durably(readme_path, readme.encode())
        self._write_durably(croissant_path, json.dumps(metadata, indent=1).encode())
        return readme_path, croissant_path

    def _create_exclusive(self, path: str, text: str) -> bool:
        """Create ``path`` with ``text`` unless it exists; False if another writer got there first."""
        if self.s3 is not None:
            try:
                return create_exclusive(self.s3, path, text.encode())
            except ObjectStoreError as exc:
                raise StoreError(f"{exc}; the version may be published already: run the command again (it "
                                 "finds its own version instead of publishing it twice)") from None

        tmp = self._tmp_beside(path)
        try:
            with open(tmp, "w") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            os.link(tmp, path)  # atomic, and fails if the version exists
        except FileExistsError:
            return False
        except OSError as exc:
            raise StoreError(f"cannot write {path} ({exc.strerror or first_line(exc)}); nothing was "
                             "published") from None
        finally:
            Path(tmp).unlink(missing_ok=True)
        try:
            fsync_path(Path(path).parent)
        except OSError as exc:  # the manifest exists: the version is published
            sys.stderr.write(f"warning: could not fsync {Path(path).parent} ({exc.strerror})\n")
        return True

    def _clean_stale_tmp(self, directory: str) -> None:
        """Remove temporaries of this host's publishers that are no longer running (crashed or killed).

        Another host's temporaries are left alone (its process ids mean nothing here): ``datasets gc``
        removes them after the grace period.
        """
        tmp_dir = f"{directory}/tmp"
        for info in self.io.get_file_info(pafs.FileSelector(tmp_dir)):
            pid, _, rest = info.base_name.partition("-")
            host = rest.rsplit("-", 1)[0] if "-" in rest else HOST_TAG  # no host: an older name
            if pid.isdigit() and host == HOST_TAG and not pid_alive(int(pid)):
                try:
                    self.io.delete_file(info.path)
                except FileNotFoundError:  # another publisher cleaned it first
                    pass


def _check_claimed_size(parquet: pq.ParquetFile, size: int, where: str) -> None:
    """Refuse a Parquet file whose row groups claim more than :data:`PARQUET_MAX_EXPANSION` x its size."""
    meta = parquet.metadata
    groups = [meta.row_group(i) for i in range(meta.num_row_groups)]
    claimed = sum(g.total_byte_size for g in groups)
    values = sum(g.column(j).num_values for g in groups for j in range(g.num_columns))
    if claimed > PARQUET_MAX_EXPANSION * size + PARQUET_SLACK_BYTES or \
            values > PARQUET_MAX_EXPANSION * size + PARQUET_SLACK_VALUES:
        raise StoreError(f"{where}: its row groups claim {claimed:,} bytes and {values:,} values "
                         f"uncompressed, more than {PARQUET_MAX_EXPANSION}x its {size:,} bytes (crafted or "
                         "corrupt); refused before decoding")


def _kind_of(path: str) -> str:
    """What a store file is, by its directory: a data file, an episode index or a manifest."""
    parent = Path(path).parent.name
    return {"index": "episode index", "manifests": "manifest"}.get(parent, "data file")


def _read_episodes(parquet: pq.ParquetFile, episodes: list[int]) -> pa.Table:
    """The rows of ``episodes``, decoding only the row groups whose id range can hold one."""
    column = parquet.schema_arrow.get_field_index("episode_id")
    groups = []
    for i in range(parquet.num_row_groups):
        stats = parquet.metadata.row_group(i).column(column).statistics if column >= 0 else None
        if stats is None or not stats.has_min_max or \
                any(stats.min <= e <= stats.max for e in episodes):
            groups.append(i)
    table = parquet.read_row_groups(groups) if groups else parquet.schema_arrow.empty_table()
    if column < 0:
        return table  # the schema check that follows refuses it
    return table.filter(pc.is_in(table.column("episode_id"), value_set=pa.array(episodes, pa.int64())))


def index_bytes(index: pa.Table) -> bytes:
    """A file's episode index as the bytes of a small Parquet file."""
    sink = pa.BufferOutputStream()
    pq.write_table(index, sink, compression="zstd")
    return sink.getvalue().to_pybytes()


def arrow_table(columns: dict[str, np.ndarray | list]) -> pa.Table:
    """Column arrays (ragged ones as ``(values, offsets)``) as an Arrow table of the rollout schema."""
    oracle = ORACLE_COLUMNS[0] in columns
    return pa.Table.from_pydict(_arrow_columns(columns, oracle), schema=arrow_schema(oracle))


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


def _arrow_columns(columns: dict, oracle: bool) -> dict[str, pa.Array]:
    out = {}
    if oracle:
        out[ORACLE_COLUMNS[0]] = pa.array(np.asarray(columns[ORACLE_COLUMNS[0]], dtype=np.float32))
        for name in ORACLE_COLUMNS[1:]:
            rows = np.asarray(columns[name], dtype=np.float32).reshape(len(columns["episode_id"]), -1)
            out[name] = pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1)), rows.shape[1]) \
                .cast(pa.list_(pa.float32()))
    for name, dtype in SCALAR_COLUMNS:
        if name in NULLABLE_COLUMNS:  # None, pandas' NA or NaN (unknown) is null
            values = [None if is_missing(v) else bool(v) for v in columns[name]]
            out[name] = pa.array(values, type=pa.from_numpy_dtype(np.dtype(dtype)))
        else:
            out[name] = pa.array(np.asarray(columns[name], dtype=dtype))
    for name in STRING_COLUMNS:
        out[name] = pa.array(np.asarray(columns[name], dtype=object).tolist(), type=pa.string())
    for name in VECTOR_COLUMNS:
        flat = np.ascontiguousarray(columns[name], dtype=np.float32).reshape(-1)
        out[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat), STATE_DIM)
    for name in RAGGED_COLUMNS:
        values, offsets = columns[name]
        out[name] = pa.ListArray.from_arrays(pa.array(np.asarray(offsets, dtype=np.int32)),
                                             pa.array(np.asarray(values, dtype=np.float32)))
    return out


def open_store(root: str | None, existing: bool = True) -> DatasetStore:
    """The store at ``root`` (a directory or ``s3://bucket/prefix``; none: $SAFELANE_STORE or ./data).

    With ``existing``, a local store that does not exist is an error: a mistyped path would otherwise
    read as an empty store.
    """
    path = store_root(root)
    if existing and "://" not in path and not os.path.isdir(path):
        where = "" if root else " (the default: --store or $SAFELANE_STORE name another)"
        raise StoreError(f"no dataset store at {path}{where}; collect, reproduce and iterate create one "
                         "(reproduce and iterate keep theirs in OUT/store and RUN_DIR/store)")
    return DatasetStore(path)
