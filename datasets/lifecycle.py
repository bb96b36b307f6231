"""``datasets filter / split / merge / compact``: new immutable versions made from existing ones.

Each operation reads the episode index, decides which episodes go where, and publishes versions
whose provenance records ``operation`` (its name, its arguments and its ``sources``, the versions it
read) beside the source's own provenance (policy, highway, ...). A data file all of whose episodes
are kept is shared, not copied: referenced as it is inside its own dataset, hard-linked (a local
store) or copied server-side (S3) into another; only a file that is cut is rewritten, one source file
at a time, so memory stays at one file's size. Like every publish, the new data files are written
first and the manifest last (exclusive create): a crash leaves unreferenced files for ``datasets gc``,
never a half version.

The manifest's ``parents`` keep their meaning (versions whose files a version extends, first in its
file list); a derived version has none, and :meth:`DatasetStore.lineage` follows ``sources``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from safelane.core.checks import check_range
from safelane.core.episode import episode_starts
from safelane.core.errors import ConfigError

from . import mixture
from .ids import DatasetId, check_name
from .rollouts import merge_statistics, table_statistics
from .schema import LABEL_GROUPS, without_seed
from .store import DatasetStore, FileEntry, Manifest, StoreError
from .where import episode_mask

OPERATIONS = ("filter", "split", "merge", "compact")
"""Names an ``operation`` record may hold."""
SPLIT_NAMES = {2: ("train", "test"), 3: ("train", "val", "test")}
"""Suffixes of the versions a split publishes, by number of parts (else ``part0``, ``part1``, ...)."""


@dataclass
class _Builder:
    """The files of one version being made, their statistics and the episodes they hold."""

    store: DatasetStore
    name: str
    files: list[FileEntry]
    stats: list[tuple[int, dict[str, Any]]]
    episodes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    """(episode ids, transitions of each) of every file added."""

    def share(self, source: DatasetId, entry: FileEntry, table: pa.Table) -> None:
        """Reference a whole source file (linked or copied server-side into another dataset)."""
        self.store.share_file(source.name, self.name, entry)
        self.add(entry, table)

    def write(self, table: pa.Table) -> None:
        """Write rows of whole episodes as a new data file."""
        entry = self.store.write_table(self.name, table, episode_bounds(table))
        self.add(entry, table)

    def add(self, entry: FileEntry, table: pa.Table) -> None:
        self.files.append(entry)
        self.stats.append((table.num_rows, table_statistics(table)))
        self.episodes.append(np.unique(table.column("episode_id").to_numpy(), return_counts=True))

    def publish(self, provenance: dict[str, Any], operation: dict[str, Any], parts: list[dict[str, Any]]
                ) -> str:
        """Publish with the source's ``provenance``, the ``operation`` and the sources' mixture ``parts``."""
        if not self.files:
            raise ConfigError(f"{operation['name']}: no episode would be left in {self.name}; "
                              "nothing was published")
        ids = np.concatenate([i for i, _ in self.episodes])
        lengths = np.concatenate([n for _, n in self.episodes])
        held = mixture.restricted(parts, ids, lengths)
        recorded = {**_inherited(provenance), "operation": operation, "mixture": held,
                    "policy": mixture.whole_policy(held)}
        if operation.get("code_version"):  # the code that made this version, not the source's
            recorded["code_version"] = operation["code_version"]
        return self.store.publish(self.name, self.files, [], merge_statistics(self.stats), recorded,
                                  datetime.now(UTC).isoformat(timespec="seconds"))


def filter_version(store: DatasetStore, text: str, where: str, as_name: str | None = None,
                   command: str = "", code_version: str = "") -> str:
    """Publish the episodes of ``text`` that ``where`` keeps (:mod:`.where`) as a new version.

    Args:
        store: the store.
        text: the source version.
        where: the episode predicate, e.g. ``not collision and n_traffic in 10..20``.
        as_name: the dataset to publish to (default ``<source>-filtered``: a derived version never
            becomes the source's latest unless asked, so a bare source name keeps meaning the source).
        command: the command line, recorded in the provenance.
        code_version: the code that runs the operation, recorded too.

    Returns:
        The new version's id.
    """
    source = store.resolve(text)
    index = store.episodes(source)
    kept = index.column("episode_id").to_numpy()[episode_mask(index, where)]
    operation = {"name": "filter", "sources": [str(source)], "where": where,
                 "episodes_kept": int(len(kept)), "episodes_of_source": index.num_rows, "command": command,
                 "code_version": code_version}
    name = as_name or derived_name(source.name, "filtered")
    return _select(store, source, kept, name).publish(store.manifest(source).provenance, operation,
                                                      mixture.components(store, source))


def split_version(store: DatasetStore, text: str, fractions: tuple[float, ...], seed: int,
                  prefix: str | None = None, command: str = "", code_version: str = "") -> list[str]:
    """Split a version by episode into ``len(fractions)`` versions ``PREFIX-train``, ``-val``, ``-test``.

    The episodes are ordered by a permutation seeded with ``seed`` and cut at the cumulative
    fractions (rounded), so every episode lands in exactly one part.
    """
    if len(fractions) < 2 or not all(f > 0 for f in fractions) or not abs(sum(fractions) - 1.0) <= 1e-9:
        raise ConfigError(f"fractions must be two or more numbers > 0 summing to 1, got {list(fractions)}")
    source = store.resolve(text)
    ids = np.sort(store.episodes(source).column("episode_id").to_numpy())
    order = np.random.default_rng(seed).permutation(ids)
    parts = np.split(order, np.round(np.cumsum(fractions)[:-1] * len(order)).astype(int))
    names = [f"{prefix or source.name}-{suffix}" for suffix in
             SPLIT_NAMES.get(len(parts), [f"part{i}" for i in range(len(parts))])]
    for name, part in zip(names, parts, strict=True):
        check_name(name)
        if len(part) == 0:
            raise ConfigError(f"split: {name} would hold no episode ({len(ids)} in {source}); "
                              "nothing was published")
    provenance, held = store.manifest(source).provenance, mixture.components(store, source)
    out = []
    for i, (name, part) in enumerate(zip(names, parts, strict=True)):
        operation = {"name": "split", "sources": [str(source)], "fractions": list(fractions), "seed": seed,
                     "part": i, "parts": names, "command": command, "code_version": code_version}
        out.append(_select(store, source, np.sort(part), name).publish(provenance, operation, held))
    return out


def merge_versions(store: DatasetStore, sources: Sequence[str], name: str, command: str = "",
                   code_version: str = "") -> str:
    """Publish the episodes of every version in ``sources``, in order, as a new version of ``name``.

    All must hold the same columns (oracle, counterfactual and propensity columns in all or none,
    recorded alike: the labels' seeds may differ) and come from the same highway. The first's episode
    ids are kept; each later one's are shifted past the largest so far when its range overlaps the ids
    so far (its files are then rewritten), else kept and its files shared. The provenance keeps what
    every source records alike, and ``mixture`` (:mod:`.mixture`) what each contributed: its policy,
    ε, command, episodes and share; the policy is ``mixture`` where they differ.
    """
    check_name(name)
    if len(sources) < 2:
        raise ConfigError(f"merge needs two or more versions, got {len(sources)}")
    ids = [store.resolve(text) for text in sources]
    repeated = sorted({str(i) for i in ids if ids.count(i) > 1})
    if repeated:
        raise ConfigError(f"merge: {', '.join(repeated)} named twice would repeat every episode")
    manifests = [store.manifest(i) for i in ids]
    for ident, manifest in zip(ids[1:], manifests[1:], strict=True):
        _check_mergeable(ids[0], manifests[0], ident, manifest)
    build, shifts, parts, low, high = _Builder(store, name, [], []), [], [], None, None
    for ident, manifest in zip(ids, manifests, strict=True):
        episode_ids = store.episodes(ident).column("episode_id").to_numpy()
        shift = 0
        if len(episode_ids) and low is not None and episode_ids.min() <= high and low <= episode_ids.max():
            shift = high + 1 - int(episode_ids.min())
        if len(episode_ids):
            first, last = int(episode_ids.min()) + shift, int(episode_ids.max()) + shift
            low, high = (first, last) if low is None else (min(low, first), max(high, last))
        _copy_all(store, ident, manifest, build, shift)
        shifts.append(shift)
        parts += mixture.shifted(mixture.components(store, ident), shift)
    operation = {"name": "merge", "sources": [str(i) for i in ids], "episode_id_shift": shifts,
                 "command": command, "code_version": code_version}
    return build.publish(_common([m.provenance for m in manifests]), operation, parts)


def _common(provenances: list[dict[str, Any]]) -> dict[str, Any]:
    """What every source of a merge records alike (the highway and the label groups, checked to agree)."""
    first, kept = provenances[0], ("highway", *LABEL_GROUPS)
    return {k: v for k, v in first.items() if k in kept or all(p.get(k) == v for p in provenances[1:])}


def compact_version(store: DatasetStore, text: str, target_mb: float, as_name: str | None = None,
                    command: str = "", code_version: str = "") -> str:
    """Publish ``text`` again with its episodes in files of about ``target_mb`` MB (whole episodes).

    A source file already between half and twice the target is shared as it is; the others' episodes
    are gathered in order and cut into files when their estimated size reaches the target. The
    default dataset is ``<source>-compacted`` (``as_name`` picks another, the source's own included).
    """
    check_range("target_mb", target_mb, above=0)
    source = store.resolve(text)
    manifest = store.manifest(source)
    target = target_mb * 1e6
    name = as_name or derived_name(source.name, "compacted")
    build, pending, pending_bytes = _Builder(store, name, [], []), [], 0.0
    for entry in manifest.files:
        table = store.read_file(source, entry)
        if not pending and target / 2 <= entry.bytes <= 2 * target:
            build.share(source, entry, table)
            continue
        per_row = entry.bytes / max(entry.rows, 1)
        for start, stop in _episode_ranges(table):
            pending.append(table.slice(start, stop - start))
            pending_bytes += (stop - start) * per_row
            if pending_bytes >= target:
                build.write(pa.concat_tables(pending))
                pending, pending_bytes = [], 0.0
    if pending:
        build.write(pa.concat_tables(pending))
    operation = {"name": "compact", "sources": [str(source)], "target_mb": target_mb,
                 "files_of_source": len(manifest.files), "command": command, "code_version": code_version}
    return build.publish(manifest.provenance, operation, mixture.components(store, source))


def derived_name(source: str, suffix: str) -> str:
    """The dataset a derived version goes to by default: the source's name and ``-suffix``.

    >>> derived_name("rollouts", "filtered")
    'rollouts-filtered'
    """
    return check_name(f"{source}-{suffix}")


def _select(store: DatasetStore, source: DatasetId, kept: np.ndarray, name: str) -> _Builder:
    """A builder holding the episodes ``kept`` of ``source``: whole files shared, cut files rewritten."""
    check_name(name)
    build = _Builder(store, name, [], [])
    wanted = pa.array(np.asarray(kept, dtype=np.int64))
    for entry in store.manifest(source).files:
        if not np.isin(store.file_index(source, entry).column("episode_id").to_numpy(), kept).any():
            continue                              # none of its episodes: not read
        table = store.read_file(source, entry)
        keep = pc.is_in(table.column("episode_id"), value_set=wanted)
        count = pc.sum(keep).as_py() or 0
        if count == table.num_rows:
            build.share(source, entry, table)
        elif count:
            build.write(table.filter(keep))
    return build


def _copy_all(store: DatasetStore, source: DatasetId, manifest: Manifest, build: _Builder, shift: int
              ) -> None:
    for entry in manifest.files:
        table = store.read_file(source, entry)
        if shift == 0:
            build.share(source, entry, table)
        else:
            shifted = pc.add(table.column("episode_id"), pa.scalar(shift, pa.int64()))
            build.write(table.set_column(table.schema.get_field_index("episode_id"), "episode_id", shifted))


def _check_mergeable(ida: DatasetId, ma: Manifest, idb: DatasetId, mb: Manifest) -> None:
    for key, what in (("oracle", "oracle columns"), ("counterfactual", "counterfactual columns"),
                      ("propensity", "propensity column"), ("highway", "highway configuration")):
        compared = without_seed if key in LABEL_GROUPS else (lambda record: record)
        if compared(ma.provenance.get(key)) != compared(mb.provenance.get(key)):
            raise ConfigError(f"merge: {ida} and {idb} differ in their {what} ({key}: "
                              f"{ma.provenance.get(key)!r} vs {mb.provenance.get(key)!r}); nothing was "
                              "published")


def _inherited(provenance: dict[str, Any]) -> dict[str, Any]:
    """The source's provenance a derived version keeps (not its idempotency key or its operation)."""
    return {k: v for k, v in provenance.items()
            if k not in ("publish_key", "operation", "command", "mixture", "merged_provenance")}


def _episode_ranges(table: pa.Table) -> list[tuple[int, int]]:
    bounds = episode_bounds(table)
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def episode_bounds(table: pa.Table) -> list[int]:
    """Rows where each episode of a table starts, and its row count at the end."""
    episode = table.column("episode_id").to_numpy()
    return [*episode_starts(episode).astype(int).tolist(), int(len(episode))]


def check_operation(manifest: Manifest) -> list[str]:
    """Problems of a derived version's ``operation`` record (for ``datasets validate``)."""
    operation = manifest.provenance.get("operation")
    if operation is None:
        return []
    if not isinstance(operation, dict) or operation.get("name") not in OPERATIONS:
        return [f"provenance operation is not one of {', '.join(OPERATIONS)}"]
    sources = operation.get("sources")
    if not isinstance(sources, list) or not sources or not all(isinstance(s, str) for s in sources):
        return ["provenance operation has no list of source versions"]
    return []


def missing_sources(store: DatasetStore, manifest: Manifest) -> list[str]:
    """Sources of a derived version the store does not hold (an id that does not resolve)."""
    out = []
    for text in manifest.sources:
        try:
            store.manifest(text)
        except StoreError:
            out.append(text)
    return out
