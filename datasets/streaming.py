"""Windows of a version larger than memory, gathered from its Parquet row groups on demand.

:class:`StreamingWindows` reads a version's episode index (no transitions) and each data file's
Parquet footer, so it knows which row group holds every episode (collect writes whole episodes per
row group). Batches are then gathered from decoded row groups held in a cache bounded in bytes
(least recently used first out): peak memory is the cache and one batch, whatever the size of the
version. Each data file's sha256 is checked once, when the version is opened, by hashing it in 1 MiB
chunks.

Shuffling stays episode-aware and seeded: a training epoch visits the row groups of its episodes in a
seeded random order, a few at a time (as many as half the cache holds), and draws its windows from
those groups in a seeded random order. Batches of a pass therefore mix only the episodes of the
groups in memory (a shuffle buffer); the split into train/validation/test is by episode and equal to
:meth:`safelane.datasets.windows.SequenceWindows.split` on the same version.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from safelane.core.definitions import STATE_DIM
from safelane.core.episode import episode_starts
from safelane.core.errors import ConfigError, first_line

from .ids import DatasetId
from .store import DatasetStore, StoreError, Version
from .windows import SequenceWindows, WindowBatch, split_episodes

HASH_CHUNK_BYTES = 1 << 20
"""Bytes read at a time while checking a data file's sha256 (1 MiB: part of the peak memory)."""
COLUMNS = ["episode_id", "state", "next_state", "action"]
"""The columns a window needs."""


@dataclass
class _Block:
    """The windows of one decoded row group."""

    windows: SequenceWindows
    nbytes: int


@dataclass
class StreamingWindows:
    """Windows of history ``h`` and horizon ``k`` of a version, read from its row groups on demand."""

    store: DatasetStore
    ident: DatasetId
    history: int
    horizon: int
    cache_bytes: int
    """Most bytes of decoded row groups held at once."""
    episode_id: np.ndarray
    """``(E,)`` every episode with at least one window, in file order."""
    group: np.ndarray
    """``(E,)`` its row group's position in :attr:`groups`."""
    windows_per_episode: np.ndarray
    """``(E,)`` its windows, ``length - h - k + 2``."""
    groups: list[tuple[str, int]]
    """``(file path, row group)`` of every row group."""
    peak_cache_bytes: int = 0
    """The most bytes the cache has held (what the memory-bound tests check)."""
    _cache: OrderedDict = field(default_factory=OrderedDict)

    @classmethod
    def open(cls, store: DatasetStore, text: str | Version, history: int, horizon: int, cache_mb: float
             ) -> StreamingWindows:
        """Index a version: its episode index, each file's row groups, each file's sha256 checked."""
        if history < 1 or horizon < 1:
            raise ConfigError(f"history and horizon must be >= 1, got {history} and {horizon}")
        version = store.version(text)
        ident, manifest = version.ident, version.manifest
        index = store.episodes(version)
        groups: list[tuple[str, int]] = []
        group_of = np.zeros(index.num_rows, dtype=np.int64)
        file_of = index.column("file").to_numpy()
        start = index.column("row_start").to_numpy()
        length = index.column("length").to_numpy().astype(np.int64)
        for i, entry in enumerate(manifest.files):
            path = store.file_path(ident.name, entry)
            bounds = _group_bounds(store, path, entry.sha256, f"{ident}: {entry.path}")
            mine = np.flatnonzero(file_of == i)
            g = np.searchsorted(bounds, start[mine], side="right") - 1
            if (start[mine] + length[mine] > bounds[g + 1]).any():
                raise StoreError(f"{ident}: {entry.path} has an episode across two row groups; "
                                 "run `datasets compact` to rewrite it")
            group_of[mine] = len(groups) + g
            groups += [(path, j) for j in range(len(bounds) - 1)]
        per_episode = np.maximum(length - history - horizon + 2, 0)
        keep = per_episode > 0
        if not keep.any():
            raise ConfigError(f"{ident}: no episode is long enough for history {history} + horizon {horizon}")
        return cls(store, ident, history, horizon, int(cache_mb * 1e6),
                   index.column("episode_id").to_numpy()[keep], group_of[keep], per_episode[keep], groups)

    def __len__(self) -> int:
        return int(self.windows_per_episode.sum())

    def split(self, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Episode ids of train/val/test: those :meth:`SequenceWindows.split` gives on the same version."""
        parts = split_episodes(np.unique(self.episode_id), fractions, seed)
        return tuple(np.sort(p) for p in parts)  # type: ignore[return-value]

    def count(self, episodes: np.ndarray) -> int:
        """Windows of the episodes ``episodes``."""
        return int(self.windows_per_episode[np.isin(self.episode_id, episodes)].sum())

    def materialize(self, episodes: np.ndarray) -> SequenceWindows:
        """The windows of ``episodes`` in memory, in file order (as the in-memory path orders them)."""
        chosen = np.isin(self.episode_id, episodes)
        parts = []
        for g in np.unique(self.group[chosen]):
            block = self._block(int(g)).windows
            wanted = np.isin(block.window_episode, episodes)
            parts.append(_subset(block, wanted))
        return _concat(parts, self.history, self.horizon)

    def batches(self, episodes: np.ndarray, batch_size: int, shuffle: bool, seed: int) -> StreamBatches:
        """An iterable of batches over the windows of ``episodes`` (reshuffled on every pass if asked)."""
        return StreamBatches(self, np.asarray(episodes), batch_size, shuffle, np.random.default_rng(seed))

    def _block(self, g: int) -> _Block:
        """Row group ``g`` decoded (from the cache, or read and cached, evicting the oldest)."""
        if g in self._cache:
            self._cache.move_to_end(g)
            return self._cache[g]
        path, j = self.groups[g]
        try:
            with self.store.io.open_input_file(path) as fh, pq.ParquetFile(fh) as parquet:
                table = parquet.read_row_group(j, columns=COLUMNS)
        except (OSError, ValueError) as exc:
            raise StoreError(f"{self.ident}: cannot read row group {j} of {path} ({exc})") from None

        def flat(name: str) -> np.ndarray:
            return table.column(name).combine_chunks().flatten().to_numpy(zero_copy_only=False) \
                .reshape(-1, STATE_DIM)

        actions = table.column("action").to_numpy().astype(np.int64)
        windows = SequenceWindows.build(table.column("episode_id").to_numpy(), flat("state"),
                                        flat("next_state"), actions, self.history, self.horizon,
                                        allow_empty=True)
        block = _Block(windows, windows.states.nbytes + windows.actions.nbytes + windows.starts.nbytes * 2)
        self._cache[g] = block
        self.peak_cache_bytes = max(self.peak_cache_bytes, sum(b.nbytes for b in self._cache.values()))
        while len(self._cache) > 1 and sum(b.nbytes for b in self._cache.values()) > self.cache_bytes:
            self._cache.popitem(last=False)
        return block

    def groups_per_buffer(self) -> int:
        """Row groups a training pass draws from at once: as many as half the cache holds (at least 1)."""
        average = max(self.windows_per_episode.sum() / max(len(self.groups), 1), 1.0)
        per_group = average * (STATE_DIM * 4 + 8 + 16) * 1.5   # a block's bytes per window, with margin
        return max(1, int(self.cache_bytes / 2 / per_group))


@dataclass
class StreamBatches:
    """Batches of :class:`WindowBatch` over some episodes' windows; ``len`` is exact."""

    stream: StreamingWindows
    episodes: np.ndarray
    batch_size: int
    shuffle: bool
    rng: np.random.Generator

    def __len__(self) -> int:
        return (self.stream.count(self.episodes) + self.batch_size - 1) // self.batch_size

    def __iter__(self) -> Iterator[WindowBatch]:
        s = self.stream
        chosen = np.isin(s.episode_id, self.episodes)
        groups = np.unique(s.group[chosen])
        if self.shuffle:
            groups = self.rng.permutation(groups)
        per = s.groups_per_buffer()
        carry: list[WindowBatch] = []
        for i in range(0, len(groups), per):
            blocks = [s._block(int(g)).windows for g in groups[i:i + per]]
            refs = np.concatenate([np.stack([np.full(len(b), k), np.arange(len(b))], 1)[
                np.isin(b.window_episode, self.episodes)] for k, b in enumerate(blocks)])
            if self.shuffle:
                refs = refs[self.rng.permutation(len(refs))]
            at = 0
            while at < len(refs):
                need = self.batch_size - sum(len(c.states) for c in carry)
                carry.append(_gather(blocks, refs[at:at + need]))
                at += need
                if sum(len(c.states) for c in carry) == self.batch_size:
                    yield _join(carry)
                    carry = []
        if carry:
            yield _join(carry)


def _gather(blocks: list[SequenceWindows], refs: np.ndarray) -> WindowBatch:
    """The windows ``refs`` (rows of ``(block, window)``), gathered block by block."""
    parts = [blocks[k].get(refs[refs[:, 0] == k, 1]) for k in np.unique(refs[:, 0])]
    return _join(parts)


def _join(parts: list[WindowBatch]) -> WindowBatch:
    if len(parts) == 1:
        return parts[0]
    return WindowBatch(*(np.concatenate(x) for x in zip(*parts, strict=True)))


def _subset(w: SequenceWindows, keep: np.ndarray) -> SequenceWindows:
    """The windows ``keep`` of a block, with a copy of only their episodes' packed states.

    An episode's windows start at its first packed state and the last one ends at its closing state,
    so ``[first start, last start + h + k)`` is exactly the episode; the block itself can then go.
    """
    starts, episodes, span = w.starts[keep], w.window_episode[keep], w.history + w.horizon
    if len(starts) == 0:
        return SequenceWindows(w.states[:0], w.actions[:0], starts, episodes, w.history, w.horizon)
    first = episode_starts(episodes)
    count = np.diff(np.r_[first, len(starts)])
    lo, hi = starts[first], starts[first + count - 1] + span
    rows = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)])
    moved = np.cumsum(np.r_[0, (hi - lo)[:-1]]) - lo
    return SequenceWindows(w.states[rows], w.actions[rows], starts + np.repeat(moved, count), episodes,
                           w.history, w.horizon)


def _concat(parts: list[SequenceWindows], history: int, horizon: int) -> SequenceWindows:
    """One window set of several, their packed arrays back to back."""
    offsets = np.cumsum([0] + [len(p.states) for p in parts[:-1]])
    return SequenceWindows(np.concatenate([p.states for p in parts]),
                           np.concatenate([p.actions for p in parts]),
                           np.concatenate([p.starts + o for p, o in zip(parts, offsets, strict=True)]),
                           np.concatenate([p.window_episode for p in parts]), history, horizon)


def _group_bounds(store: DatasetStore, path: str, sha256: str, where: str) -> np.ndarray:
    """Row boundaries of a file's row groups (``[0, n1, n1 + n2, ...]``), its sha256 checked in chunks."""
    digest = hashlib.sha256()
    try:
        with store.io.open_input_stream(path) as fh:
            while chunk := fh.read(HASH_CHUNK_BYTES):
                digest.update(chunk)
        if digest.hexdigest() != sha256:
            raise StoreError(f"{where} does not match its sha256 (corrupt or tampered); run "
                             "`datasets validate`")
        with store.io.open_input_file(path) as fh, pq.ParquetFile(fh) as parquet:
            rows = [parquet.metadata.row_group(i).num_rows for i in range(parquet.num_row_groups)]
    except FileNotFoundError:
        raise StoreError(f"{where} is missing") from None
    except StoreError:
        raise
    except (pa.ArrowInvalid, ValueError) as exc:  # the bytes (their sha256 matched) do not parse
        raise StoreError(f"{where}: not a readable Parquet file ({first_line(exc)})") from None
    except OSError as exc:  # the store: a dropped connection, a timeout, a refused request
        raise StoreError(f"{where}: cannot read it from the store ({first_line(exc)})") from None
    return np.r_[0, np.cumsum(rows)]
