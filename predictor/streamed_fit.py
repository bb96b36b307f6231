"""``fit-rnn --memory-mb`` and ``predictor-report --memory-mb``: versions larger than memory.

When the windows of a version would take more memory than the cap (:data:`IN_MEMORY_BYTES_PER_ROW`
per transition), a fit streams its batches from the version's row groups
(:class:`safelane.datasets.streaming.StreamingWindows`, with a quarter of the cap as its cache), fits
the normalization on the first training windows, as the in-memory path does (as many as another
quarter of the cap holds, at most the in-memory path's 200,000), and scores a seeded sample of whole
test (and validation) episodes whose windows fit in that quarter too. The
episode split is the in-memory one; the report says how many of the split's windows it scored. When
the version fits, nothing changes: the in-memory path runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from safelane.core.definitions import STATE_DIM
from safelane.core.errors import ConfigError
from safelane.datasets.store import DatasetStore, Version
from safelane.datasets.streaming import StreamingWindows

IN_MEMORY_BYTES_PER_ROW = 600
"""Peak bytes per transition of the in-memory path (read columns, packed states, window index), as
measured by ``benchmarks/bench_windows.py`` (RESULTS.md, "Versions larger than memory")."""
NORMALIZER_WINDOWS = 200_000
"""Training windows the normalization is fitted on (the in-memory path's first 200,000 too)."""


def in_memory_bytes(store: DatasetStore, dataset: str | Version) -> int:
    """Estimated peak bytes of building a version's windows in memory."""
    return store.manifest(dataset).rows * IN_MEMORY_BYTES_PER_ROW


def should_stream(store: DatasetStore, dataset: str | Version, memory_mb: float | None) -> bool:
    """Whether a version's in-memory windows would exceed ``memory_mb`` (never without a cap)."""
    return memory_mb is not None and in_memory_bytes(store, dataset) > memory_mb * 1e6


def open_stream(store: DatasetStore, dataset: str | Version, history: int, horizon: int, memory_mb: float
                ) -> StreamingWindows:
    """The version's streamed windows, a quarter of ``memory_mb`` as their cache."""
    if memory_mb < 4:
        raise ConfigError(f"memory_mb must be >= 4 to stream a version, got {memory_mb}")
    return StreamingWindows.open(store, dataset, history, horizon, cache_mb=memory_mb / 4)


def window_bytes(history: int, horizon: int) -> int:
    """Bytes one scored window takes in a report: its arrays and three methods' predictions."""
    return (history + horizon) * STATE_DIM * 4 + history * 8 + 4 * horizon * STATE_DIM * 4


def sample_episodes(stream: StreamingWindows, episodes: np.ndarray, max_windows: int, seed: int
                    ) -> np.ndarray:
    """Whole episodes of ``episodes`` in a seeded random order until their windows reach ``max_windows``.

    All of them when they fit; sorted (file order, as the in-memory path scores them).
    """
    if stream.count(episodes) <= max_windows:
        return np.sort(episodes)
    windows_of = dict(zip(stream.episode_id.tolist(), stream.windows_per_episode.tolist(), strict=True))
    order = np.random.default_rng(seed).permutation(episodes)
    counts = np.array([windows_of[int(e)] for e in order])
    take = max(1, int(np.searchsorted(np.cumsum(counts), max_windows, side="right")))
    return np.sort(order[:take])


@dataclass
class Scored:
    """A sample of a split to score in memory, and what it is a sample of."""

    episodes: np.ndarray
    """The sampled episode ids."""
    windows: int
    """Their windows."""
    of_windows: int
    """The windows of the whole split."""
    of_episodes: int
    """The episodes of the whole split."""

    def note(self, cache_mb: float) -> str:
        """How a report describes it."""
        if self.windows == self.of_windows:
            return f"all {self.of_windows:,} windows, streamed from row groups ({cache_mb:g} MB cache)"
        return (f"a seeded sample of {len(self.episodes):,} of its {self.of_episodes:,} episodes "
                f"({self.windows:,} of {self.of_windows:,} windows), streamed from row groups "
                f"({cache_mb:g} MB cache)")


def scored_sample(stream: StreamingWindows, episodes: np.ndarray, memory_mb: float, seed: int) -> Scored:
    """The episodes of a split a report scores: all, or as many as a quarter of the cap holds."""
    chosen = sample_episodes(stream, episodes, scored_cap(stream, memory_mb), seed)
    return Scored(chosen, stream.count(chosen), stream.count(episodes), len(episodes))


def normalizer_windows(stream: StreamingWindows, memory_mb: float) -> int:
    """Training windows the normalization is fitted on: :data:`NORMALIZER_WINDOWS`, or fewer.

    Fewer when a quarter of the cap holds fewer (:func:`scored_cap`).
    """
    return min(NORMALIZER_WINDOWS, scored_cap(stream, memory_mb))


def scored_cap(stream: StreamingWindows, memory_mb: float) -> int:
    """Windows a quarter of ``memory_mb`` holds, with their predictions."""
    return max(1, int(memory_mb * 1e6 / 4 / window_bytes(stream.history, stream.horizon)))


def first_training_windows(stream: StreamingWindows, train: np.ndarray, n: int) -> np.ndarray:
    """Training episodes in file order whose windows make up the first ``n``."""
    ordered = stream.episode_id[np.isin(stream.episode_id, train)]
    counts = stream.windows_per_episode[np.isin(stream.episode_id, train)]
    take = int(np.searchsorted(np.cumsum(counts), n, side="left")) + 1
    return ordered[:take]


def stream_info(stream: StreamingWindows, memory_mb: float) -> dict[str, Any]:
    """What a report records about a streamed version."""
    return {"memory_mb": memory_mb, "cache_mb": stream.cache_bytes / 1e6, "row_groups": len(stream.groups),
            "peak_cache_mb": round(stream.peak_cache_bytes / 1e6, 2)}

