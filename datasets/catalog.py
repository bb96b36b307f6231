"""The store's catalog: dataset names, versions, manifests, lineage and where a version's files are."""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.fs as pafs

from safelane.core.errors import SafelaneError
from safelane.core.records import MAX_JSON_BYTES

from .errors import StoreError
from .ids import DatasetId, parse_id

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass
from .manifest import FileEntry, Manifest, Version


class Catalog:
    """Names, versions and manifests (mixed into :class:`~.store.DatasetStore`)."""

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
        """The version and every ancestor, each once, breadth first (a merge's every source and theirs).

        An ancestor whose manifest cannot be read is listed as ``ID (unreadable)`` and not followed.
        """
        start = str(self.manifest(text).id)
        seen, queue, out = {start}, [start], [start]
        while queue:
            current = queue.pop(0)
            try:
                ups = self.manifest(current).inputs
            except SafelaneError:
                out[out.index(current)] = f"{current} (unreadable)"
                continue
            for up in ups:
                if up not in seen:
                    seen.add(up)
                    queue.append(up)
                    out.append(up)
        return out

    def lineage_text(self, text: str | DatasetId, limit: int = 64) -> str:
        """The lineage as one line, every ancestor: ``a@v3 <- a@v2 <- a@v1``.

        A version of several inputs reads ``m@v1 <- (a@v1; b@v2 <- b@v1)``; at most ``limit`` versions
        are written (then ``...``).
        """
        budget = [limit]

        def walk(ident: str, seen: frozenset[str]) -> str:
            budget[0] -= 1
            if budget[0] < 0:
                return "..."
            try:
                ups = [u for u in self.manifest(ident).inputs if u not in seen]
            except SafelaneError:
                return f"{ident} (unreadable)"
            if not ups:
                return ident
            inner = [walk(u, seen | {ident}) for u in ups]
            return f"{ident} <- {inner[0]}" if len(inner) == 1 else f"{ident} <- ({'; '.join(inner)})"
        return walk(str(self.manifest(text).id), frozenset())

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

    def stored_files(self, name: str) -> list[tuple[str, str]]:
        """``(path, path relative to the dataset)`` of its data files, episode indexes and temporaries."""
        out = []
        for sub in ("files", "index", "tmp"):
            where = f"{self._dir(name)}/{sub}"
            if self._exists(where):
                out += [(i.path, f"{sub}/{i.base_name}") for i in self._list(where)
                        if i.type == pafs.FileType.File]
        return out
