"""Which episodes of a version a predictor has already seen: its training lineage, by episode.

An artifact records the version it was fitted on (``dataset``) and the split of that version's
episodes (``split``, ``split_seed``): the train and validation episodes are the ones it learned from
or was selected on. Another version may hold the same episodes (a ``filter``, ``split``, ``merge`` or
``compact`` of it, a re-collection with oracle columns, a pull into another store): an episode keeps
its seed, length, return and traffic through every one of those, so those four values identify it
(an episode id does not: ``merge`` shifts ids). A report scores only the episodes the artifact has not
seen unless asked to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from safelane.core.errors import ConfigError, SafelaneError
from safelane.datasets.store import DatasetStore, Version
from safelane.datasets.windows import SequenceWindows, split_episodes

FINGERPRINT = ("seed", "length", "return", "n_traffic")
"""Episode-index columns that identify an episode across derived versions."""


@dataclass(frozen=True)
class TrainingOverlap:
    """The episodes of a scored version that an artifact trained or was validated on."""

    trained_on: str | None
    """The version the artifact was fitted on (its metadata's ``dataset``)."""
    known: bool
    """Whether that version and its split could be read (else nothing is known to overlap)."""
    seen: np.ndarray
    """Episode ids of the scored version in the artifact's train or validation split."""
    episodes: int
    """Episodes of the scored version."""

    def record(self) -> dict[str, Any]:
        """The overlap as report JSON."""
        return {"trained_on": self.trained_on, "known": self.known, "seen_episodes": int(len(self.seen)),
                "episodes": self.episodes}


def _fingerprints(index: Any, rows: np.ndarray | None = None) -> list[tuple]:
    columns = [index.column(name).to_numpy() for name in FINGERPRINT]
    picked = range(index.num_rows) if rows is None else rows
    return [tuple(c[i].item() for c in columns) for i in picked]


def check_split_versions(store: DatasetStore, versions: dict[str, Version]) -> None:
    """Refuse train/val/test versions that are not splits of one source.

    They must share an ancestor and a highway, and no episode may be in two of them (by its
    fingerprint, which survives every derivation).

    Args:
        store: their store.
        versions: ``{"train": ..., "val": ..., "test": ...}``.
    """
    named = {part: str(v.ident) for part, v in versions.items()}
    lineages = [set(store.lineage(v.ident)) for v in versions.values()]
    if not set.intersection(*lineages):
        raise ConfigError(f"{', '.join(named.values())} share no ancestor (make the three with "
                          "`datasets split`, or split one version with --split)")
    highways = {part: v.manifest.highway() for part, v in versions.items()}
    for part, highway in highways.items():
        if highway != highways["train"]:
            raise ConfigError(f"{named[part]} was collected on another highway than {named['train']}")
    prints = {part: set(_fingerprints(store.episodes(v))) for part, v in versions.items()}
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        shared = prints[a] & prints[b]
        if shared:
            raise ConfigError(f"{len(shared)} episode(s) are in both {named[a]} and {named[b]} "
                              "(an episode in two splits would be scored on what it learned)")


def check_shared_windows(windows: dict[str, SequenceWindows], named: dict[str, str]) -> None:
    """Refuse train/val/test windows of which any two parts share a window, byte for byte.

    The fingerprint of :func:`check_split_versions` names an episode, not its content: two collections
    from the same seeds with ε = 0 and ε = 0.02 hold different episodes whose first steps (until the
    first random action) are the same windows. So the windows themselves are compared: each window's
    states, actions and targets hashed to 64 bits (:func:`window_keys`; a false match has probability
    about ``W^2 / 2^64``).

    Args:
        windows: ``{"train": ..., "val": ..., "test": ...}``.
        named: each part's version id, for the message.
    """
    keys = {part: np.unique(window_keys(w)) for part, w in windows.items()}
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        shared = np.intersect1d(keys[a], keys[b], assume_unique=True)
        if len(shared):
            raise ConfigError(f"{len(shared)} of the {len(keys[b])} windows of {named[b]} are also windows "
                              f"of {named[a]} (episodes from the same seeds share their first steps); "
                              "collect the splits from other seeds, or split one version")


def window_keys(windows: SequenceWindows, chunk: int = 1 << 15) -> np.ndarray:
    """``(W,)`` uint64: a 64-bit hash of each window's bytes (states, actions, targets)."""
    out = np.empty(len(windows), dtype=np.uint64)
    weights = None
    for at in range(0, len(windows), chunk):
        states, actions, targets = windows.get(np.arange(at, min(at + chunk, len(windows))))
        words = np.concatenate([states.reshape(len(states), -1).view(np.uint32).astype(np.uint64),
                                actions.astype(np.uint64), targets.reshape(len(targets), -1)
                                .view(np.uint32).astype(np.uint64)], axis=1)
        if weights is None:  # fixed odd multipliers, one per word position
            weights = np.random.default_rng(0x5AFE).integers(1, 2**63, words.shape[1], dtype=np.uint64) * \
                np.uint64(2) + np.uint64(1)
        mixed = (words + np.arange(1, words.shape[1] + 1, dtype=np.uint64)) * weights
        h = np.bitwise_xor.reduce(mixed ^ (mixed >> np.uint64(29)), axis=1)
        out[at:at + len(states)] = h * np.uint64(0x9E3779B97F4A7C15)
    return out


def training_overlap(store: DatasetStore, meta: dict[str, Any], scored: str | Version) -> TrainingOverlap:
    """The episodes of version ``scored`` that the artifact with metadata ``meta`` has seen.

    An artifact fitted on given splits (``split_datasets``) has seen every episode of its train and
    validation versions; one fitted on a split of one version, those of its train and validation parts.
    """
    index = store.episodes(scored)
    trained_on = meta.get("dataset") if isinstance(meta.get("dataset"), str) else None
    unknown = TrainingOverlap(trained_on, False, np.zeros(0, np.int64), index.num_rows)
    given = meta.get("split_datasets")
    if trained_on is not None and isinstance(given, dict):
        try:
            known = {f for part in ("train", "val") for f in _fingerprints(store.episodes(given[part]))}
        except (SafelaneError, KeyError, TypeError):
            return unknown
        return _seen(index, known, trained_on)
    if trained_on is None or "split" not in meta or "split_seed" not in meta:
        return unknown
    try:
        source = store.episodes(trained_on)
    except SafelaneError:
        return unknown
    needed = int(meta["history"]) + int(meta["horizon"]) - 1      # the shortest episode with a window
    length = source.column("length").to_numpy()
    ids = source.column("episode_id").to_numpy()
    train, val, _ = split_episodes(np.sort(ids[length >= needed]), tuple(meta["split"]),
                                   int(meta["split_seed"]))
    learned = np.flatnonzero(np.isin(ids, np.concatenate([train, val])))
    return _seen(index, set(_fingerprints(source, learned)), trained_on)


def _seen(index: Any, known: set[tuple], trained_on: str) -> TrainingOverlap:
    """The overlap of the episodes of ``index`` whose fingerprints are ``known``."""
    mine = _fingerprints(index)
    episode_ids = index.column("episode_id").to_numpy()
    seen = np.asarray([e for e, f in zip(episode_ids, mine, strict=True) if f in known], dtype=np.int64)
    return TrainingOverlap(trained_on, True, seen, index.num_rows)
