"""A version's windows as torch datasets: in memory (map-style) or streamed from its row groups.

Both split episodes as ``fit-rnn`` does (a seeded permutation of episode ids, fractions train / val /
test), so ``split="test"`` with ``fit-rnn``'s seed holds exactly the windows its report scores. An item
is ``(states (h, 20), actions (h,), targets (k, 20))`` in physical units, what the predictor's
``loss`` takes; with ``normalized=True`` it is what the network itself sees and is trained towards:
states standardized by the training windows' :class:`~safelane.predictor.normalizer.Normalizer` and
targets as the residual from the constant-velocity extrapolation in units of ``delta_std``.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from safelane.core.errors import ConfigError
from safelane.datasets.access import DatasetVersion, open_dataset
from safelane.datasets.windows import SequenceWindows, WindowBatch

from .baselines import constant_velocity
from .data import load_windows
from .normalizer import Normalizer

SPLITS = ("train", "val", "test", "all")
"""The parts a window dataset can hold."""


def _version(dataset: DatasetVersion | str, store: str | None) -> DatasetVersion:
    return dataset if isinstance(dataset, DatasetVersion) else open_dataset(dataset, store)


def _part(split: str, parts: tuple[np.ndarray, np.ndarray, np.ndarray], count: int) -> np.ndarray:
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    return np.arange(count) if split == "all" else parts[SPLITS.index(split)]


class _Normalizing:
    """What both datasets share: the normalizer of the training windows and the item transform."""

    normalizer: Normalizer
    normalized: bool
    dt_s: float
    sensing_range_m: float

    def _items(self, batch: WindowBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        states, actions, targets = batch
        if self.normalized:
            n = self.normalizer
            cv = constant_velocity(states, targets.shape[1], self.dt_s, self.sensing_range_m)
            targets = ((targets - cv) / n.delta_std).astype(np.float32)
            states = ((states - n.state_mean) / n.state_std).astype(np.float32)
        return torch.from_numpy(np.ascontiguousarray(states)), torch.from_numpy(actions), \
            torch.from_numpy(np.ascontiguousarray(targets))


class WindowDataset(_Normalizing, Dataset):
    """Every window of a version (or of one split part) in memory, indexed like a list.

    Args:
        dataset: a :class:`~safelane.datasets.access.DatasetVersion` or a version id.
        history: states per window (h).
        horizon: future states per window (k).
        split: ``train``, ``val``, ``test`` or ``all``.
        store: the store of a version id (as for the commands by default).
        fractions: train / val / test fractions of the episodes (``fit-rnn --split``).
        seed: the split's seed (``fit-rnn --seed``).
        normalized: items in the network's units (see the module docstring).
    """

    def __init__(self, dataset: DatasetVersion | str, history: int, horizon: int, split: str = "all",
                 store: str | None = None, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
                 seed: int = 0, normalized: bool = False) -> None:
        version = _version(dataset, store)
        self.version = version
        data = load_windows(version.store, version.version, history, horizon)
        self.windows: SequenceWindows = data.windows
        parts = self.windows.split(fractions, seed=seed)
        self.index = _part(split, parts, len(self.windows))
        train = self.windows.get(parts[0] if len(parts[0]) else np.arange(len(self.windows)))
        self.dt_s, self.sensing_range_m = data.highway.dt_s, data.highway.sensing_range_m
        self.normalizer = Normalizer.fit(train.states, train.targets, self.dt_s, self.sensing_range_m)
        self.normalized = normalized
        self._labels = data.action_labels() if data.counterfactual is not None else None

    @property
    def action_labels(self) -> torch.Tensor | None:
        """``(len, 8)`` each window's counterfactual labels, in item order (None without them).

        The label of a window is its last step's ``cf_risk`` (NaN where that step was not labelled).
        """
        return None if self._labels is None else torch.from_numpy(self._labels[self.index])

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} of {len(self)}")
        states, actions, targets = self._items(self.windows.get(self.index[[i]]))
        return states[0], actions[0], targets[0]


class StreamingWindowDataset(_Normalizing, IterableDataset):
    """The windows of a version larger than memory, read from its row groups as they are iterated.

    Memory stays under ``cache_mb`` of decoded row groups; each pass visits the row groups in a new
    seeded order (windows shuffled within the buffer) when ``shuffle``. The normalizer is fitted on a
    sample of training windows (at most ``normalizer_windows``). Takes the arguments of
    :class:`WindowDataset`, and:

    Args:
        batch_size: windows per item; an item is a batch (use ``DataLoader(ds, batch_size=None)``).
        shuffle: new order each pass.
        cache_mb: most memory of decoded row groups.
        normalizer_windows: most training windows the normalizer is fitted on.
    """

    def __init__(self, dataset: DatasetVersion | str, history: int, horizon: int, split: str = "all",
                 store: str | None = None, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
                 seed: int = 0, normalized: bool = False, batch_size: int = 256, shuffle: bool = True,
                 cache_mb: float = 256.0, normalizer_windows: int = 100_000) -> None:
        from safelane.datasets.streaming import StreamingWindows

        version = _version(dataset, store)
        self.version = version
        self.stream = StreamingWindows.open(version.store, version.version, history, horizon, cache_mb)
        parts = self.stream.split(fractions, seed=seed)
        self.episodes = np.concatenate(parts) if split == "all" else _part(split, parts, 0)
        self.batch_size, self.shuffle, self.seed, self.passes = batch_size, shuffle, seed, 0
        highway = version.highway
        self.dt_s, self.sensing_range_m = highway.dt_s, highway.sensing_range_m
        self.normalizer = self._fit_normalizer(parts[0] if len(parts[0]) else self.episodes,
                                               normalizer_windows)
        self.normalized = normalized

    def _fit_normalizer(self, episodes: np.ndarray, most: int) -> Normalizer:
        states, targets, seen = [], [], 0
        for batch in self.stream.batches(episodes, min(most, 4096), False, self.seed):
            states.append(batch.states)
            targets.append(batch.targets)
            seen += len(batch.states)
            if seen >= most:
                break
        return Normalizer.fit(np.concatenate(states)[:most], np.concatenate(targets)[:most], self.dt_s,
                              self.sensing_range_m)

    def __len__(self) -> int:
        return (self.stream.count(self.episodes) + self.batch_size - 1) // self.batch_size

    def __iter__(self) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """One pass over the windows, each yielded once.

        Under a ``DataLoader`` with workers each worker streams its own share of the row groups
        (``group % num_workers == id``): not every window once per worker.
        """
        self.passes += 1
        for batch in self.stream.batches(self._worker_share(), self.batch_size, self.shuffle,
                                         self.seed + self.passes):
            yield self._items(batch)

    def _worker_share(self) -> np.ndarray:
        """The episodes this process streams: all of them, or a DataLoader worker's row groups."""
        info = get_worker_info()
        if info is None or info.num_workers <= 1:
            return self.episodes
        s = self.stream
        mine = s.episode_id[s.group % info.num_workers == info.id]
        return self.episodes[np.isin(self.episodes, mine)]
