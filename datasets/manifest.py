"""A version's manifest (``NAME/manifests/vN.json``): its files with their digests, parents, statistics."""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from safelane.core.checks import check_fields
from safelane.core.records import DuplicateKeyError, loads_json, parse_record

from .errors import StoreError
from .ids import DatasetId
from .schema import (
    SCHEMA_VERSION,
    major,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.rl.highway.config import HighwayConfig


MANIFEST_FORMAT = "1.0"
"""Version of the manifest layout; readers refuse a newer major version."""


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

    @property
    def sources(self) -> list[str]:
        """The versions a derived version was made from (empty for a collected or imported one)."""
        operation = self.provenance.get("operation")
        if not isinstance(operation, dict) or not isinstance(operation.get("sources"), list):
            return []
        return [s for s in operation["sources"] if isinstance(s, str)]

    @property
    def inputs(self) -> list[str]:
        """Every version it was made from: its parents, then a derived version's sources (each once)."""
        return list(dict.fromkeys([*self.parents, *self.sources]))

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
