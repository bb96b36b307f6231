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

from safelane.core.errors import SafelaneError
from safelane.datasets.store import DatasetStore, Version
from safelane.datasets.windows import split_episodes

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


def training_overlap(store: DatasetStore, meta: dict[str, Any], scored: str | Version) -> TrainingOverlap:
    """The episodes of version ``scored`` that the artifact with metadata ``meta`` has seen."""
    index = store.episodes(scored)
    trained_on = meta.get("dataset") if isinstance(meta.get("dataset"), str) else None
    unknown = TrainingOverlap(trained_on, False, np.zeros(0, np.int64), index.num_rows)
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
    known = set(_fingerprints(source, learned))
    mine = _fingerprints(index)
    episode_ids = index.column("episode_id").to_numpy()
    seen = np.asarray([e for e, f in zip(episode_ids, mine, strict=True) if f in known], dtype=np.int64)
    return TrainingOverlap(trained_on, True, seen, index.num_rows)
