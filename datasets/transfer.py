"""Copy versions between stores (``datasets push`` / ``pull``) and collect unreferenced files (``gc``).

A copy takes a version and every version it descends from (its parents, theirs, ...: the destination
must be able to validate it), oldest first. For each, the data files come first (each with its
episode index), each verified against its sha256 as it arrives (a file the destination already
holds with the right bytes is not copied again), and the manifest last, created exactly at the
source's ``name@vN``. An interrupted copy therefore leaves at most content-addressed files no
manifest names, and a rerun copies only what is missing. A file already at the destination counts
only if its bytes match its sha256 (a version the destination holds is checked file by file too), so
a copy repairs a corrupt file instead of keeping it. A destination whose ``name@vN`` differs
from the source's is refused before anything is written, and so is a source version that does not
validate (a manifest edited within its schema, ``"rows": 999999``, would be copied as it is and fail
``datasets validate`` at both ends). The destination writes the version's
dataset card itself.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field

from safelane.core.failpoints import crash_point

from .ids import DatasetId
from .store import DatasetStore, FileEntry, StoreError
from .validate import validate


@dataclass
class Transfer:
    """What a copy did."""

    id: str
    """The version asked for."""
    copied: list[str] = field(default_factory=list)
    """Versions committed by this copy, oldest first."""
    present: list[str] = field(default_factory=list)
    """Versions the destination already held, identical."""
    files_copied: int = 0
    """Data files written."""
    bytes_copied: int = 0
    """Their bytes."""
    files_present: int = 0
    """Data files already there with the right bytes."""


def copy_version(src: DatasetStore, dst: DatasetStore, text: str) -> Transfer:
    """Copy version ``text`` of ``src`` and its ancestors to ``dst`` (see the module docstring)."""
    if src.uri == dst.uri:
        raise StoreError(f"source and destination are the same store ({src.uri})")
    ident = src.resolve(text)
    chain = [(v, src.manifest(v)) for v in _ancestors(src, ident)]
    published = {name: set(dst.versions(name)) for name in {v.name for v, _ in chain}}   # one listing each
    there = {v for v, _ in chain if v.version in published[v.name]}
    for version, manifest in chain:                     # refuse a conflict before writing anything
        if version in there and dst.manifest(version).to_json() != manifest.to_json():
            raise StoreError(f"{version} exists in {dst.uri} with other content; nothing was copied")
    for version, _ in chain:                            # and a version that is not whole: it is copied as is
        if version not in there:
            problems = validate(src, str(version))
            if problems:
                raise StoreError(f"{version} in {src.uri} does not validate ({problems[0]}); nothing was "
                                 "copied; run `datasets validate`")
    done = Transfer(str(ident))
    for version, manifest in chain:
        for entry in manifest.files:     # a present version's files too: a corrupt one is repaired
            _copy_file(src, dst, version.name, entry, done)
        if version in there:
            done.present.append(str(version))
            continue
        if not dst.commit_manifest(manifest) and dst.manifest(version).to_json() != manifest.to_json():
            raise StoreError(f"{version} was created in {dst.uri} by another writer during the copy")
        dst.write_card_or_warn(str(version))
        done.copied.append(str(version))
    return done


def _ancestors(store: DatasetStore, ident: DatasetId) -> list[DatasetId]:
    """``ident`` and every version it descends from, each after its parents."""
    order: list[DatasetId] = []

    def visit(v: DatasetId, path: tuple[DatasetId, ...]) -> None:
        if v in order:
            return
        if v in path:
            raise StoreError(f"{v}: its parents form a cycle; run `datasets validate`")
        for parent in store.manifest(v).parents:
            visit(store.resolve(parent), (*path, v))
        order.append(v)

    visit(ident, ())
    return order


def _copy_file(src: DatasetStore, dst: DatasetStore, name: str, entry: FileEntry, done: Transfer) -> None:
    dst.begin_publish(name)          # before anything is written or reused (datasets gc)
    _copy_index(src, dst, name, entry)
    if dst.holds(dst.file_path(name, entry), entry.sha256):
        done.files_present += 1
        return
    data = src.read_bytes(src.file_path(name, entry))
    if hashlib.sha256(data).hexdigest() != entry.sha256:
        raise StoreError(f"{name}: {entry.path} in {src.uri} does not match its sha256 (corrupt); nothing "
                         "more was copied; run `datasets validate`")
    dst.put_file(name, entry, data.to_pybytes())
    done.files_copied += 1
    done.bytes_copied += entry.bytes
    crash_point("store:copied-file")


def _copy_index(src: DatasetStore, dst: DatasetStore, name: str, entry: FileEntry) -> None:
    """Copy a data file's episode index (verified), unless the destination holds it or it has none."""
    source = src.index_path(name, entry)
    if source is None:
        return
    if dst.holds(dst.index_path(name, entry), entry.index_sha256):
        return
    data = src.read_bytes(source)
    if hashlib.sha256(data).hexdigest() != entry.index_sha256:
        raise StoreError(f"{name}: the episode index of {entry.path} in {src.uri} does not match its sha256 "
                         "(corrupt); nothing more was copied; run `datasets validate`")
    dst.put_index(name, entry, data.to_pybytes())


DURATION = re.compile(r"(\d+(?:\.\d+)?)([smhd])")
"""A grace period: a number and a unit, e.g. ``90s``, ``30m``, ``12h``, ``7d``."""
UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400}


def parse_duration(text: str) -> float:
    """Seconds of ``90s``, ``30m``, ``12h`` or ``7d``."""
    m = DURATION.fullmatch(text.strip())
    if m is None:
        raise ValueError(f"expected a duration such as 90s, 30m, 12h or 7d, got {text!r}")
    return float(m.group(1)) * UNIT_S[m.group(2)]


@dataclass
class Collection:
    """What ``gc`` found and removed."""

    removed: list[str] = field(default_factory=list)
    """Unreferenced files older than the grace period (removed unless a dry run)."""
    kept_young: int = 0
    """Unreferenced files younger than the grace period (a publish in progress may own them)."""
    referenced: int = 0
    """Files some manifest names (never removed)."""
    skipped: list[str] = field(default_factory=list)
    """Datasets left alone because a manifest could not be read (its references are unknown)."""
    publishing: list[str] = field(default_factory=list)
    """Datasets left alone because a publish is in progress there (``NAME: its intent``)."""
    kept_for_publish: int = 0
    """Unreferenced files kept because a publish in progress may own them (:mod:`.intents`)."""
    put_back: int = 0
    """Files set aside by a gc that died, returned to their place first."""


def _paths(entry: FileEntry) -> list[str]:
    """The store files an entry names, relative to the dataset: its data and its episode index."""
    return [entry.path] + ([f"index/{entry.index_sha256}.parquet"] if entry.index_sha256 else [])


def _referenced(store: DatasetStore, name: str) -> set[str]:
    """Every store file (relative to the dataset) a manifest of ``name`` names; StoreError if unreadable."""
    return {path for v in store.versions(name) for e in store.manifest(DatasetId(name, v)).files
            for path in _paths(e)}


def collect_garbage(store: DatasetStore, older_than_s: float, dry_run: bool = False) -> Collection:
    """Remove data files and indexes no manifest references and temporaries, older than ``older_than_s``.

    Per dataset: files are listed first, then the intents of publishes in progress (none may be live,
    else the dataset is left alone), then the manifests. Each file to remove is set aside first; the
    intents and manifests are read again, and a file that a publish begun meanwhile may own, or that a
    manifest committed meanwhile names, is put back (:mod:`.intents`). A publisher checks its files
    just before committing, so a version never names a file gc removed.
    """
    out = Collection()
    now = store.store_now   # ages on the store's clock, not this host's
    for name in store.dataset_dirs():
        if not dry_run:
            out.put_back += store.put_back_abandoned(name)
        listed = store.stored_files(name)
        live = store.live_publishes(name, older_than_s, remove_stale=not dry_run)
        try:
            referenced = _referenced(store, name)
        except StoreError as exc:
            out.skipped.append(f"{name}: {exc}")
            continue
        candidates = []
        for path, relative in listed:
            if relative in referenced:
                out.referenced += 1
            elif live:
                out.kept_for_publish += 1
            elif now() - store.modified_at(path) < older_than_s:
                out.kept_young += 1
            else:
                candidates.append((path, relative))
        if live:
            out.publishing.append(f"{name}: {live[0]}")
        if dry_run:
            out.removed += [path for path, _ in candidates]
        elif candidates:
            _remove_set_aside(store, name, candidates, older_than_s, out)
    return out


def _remove_set_aside(store: DatasetStore, name: str, candidates: list[tuple[str, str]], older_than_s: float,
                      out: Collection) -> None:
    """Set the candidates aside, look again, then delete them or put them back."""
    aside = [(path, relative, store.set_aside(name, path, relative)) for path, relative in candidates]
    live = store.live_publishes(name, older_than_s)
    try:
        referenced = _referenced(store, name)
    except StoreError:
        referenced, live = set(), ["a manifest became unreadable"]
    for path, relative, moved in aside:
        if moved is None:
            continue                                    # gone meanwhile: nothing to do
        if live or relative in referenced:
            store.put_back(name, moved, relative)
            out.kept_for_publish += 1
        else:
            store.remove(moved)
            out.removed.append(path)
