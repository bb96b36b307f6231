"""Sequence windows for k-step prediction: history h, horizon k, never crossing an episode.

A window at step t of an episode holds the states ``s_{t-h+1..t}`` and actions ``a_{t-h+1..t}``
(the current action included) and the targets ``s_{t+1..t+k}``. An episode of T transitions has
T + 1 states (its last ``next_state`` closes it), so it yields ``T - h - k + 2`` windows. Episodes are
split into train/val/test by a seeded permutation of their ids, so a split never leaks an episode.

>>> import numpy as np
>>> ep = np.repeat([0, 1], [5, 3]); state = np.arange(8, dtype=np.float32)[:, None].repeat(20, 1)
>>> w = SequenceWindows.build(ep, state, state + 1, np.zeros(8, np.int64), history=2, horizon=2)
>>> len(w), w.get(np.array([0]))[2][0, :, 0].tolist()
(4, [2.0, 3.0])
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from safelane.core.episode import episode_starts
from safelane.core.errors import ConfigError


class WindowBatch(NamedTuple):
    """A batch of windows."""

    states: np.ndarray
    """``(n, h, 20)`` physical states ``s_{t-h+1..t}``."""
    actions: np.ndarray
    """``(n, h)`` executed actions ``a_{t-h+1..t}``."""
    targets: np.ndarray
    """``(n, k, 20)`` future states ``s_{t+1..t+k}``."""


@dataclass
class SequenceWindows:
    """Every window of a set of episodes, held in memory and indexed in batches."""

    states: np.ndarray
    """``(S, 20)`` float32: each episode's T + 1 states, episodes back to back."""
    actions: np.ndarray
    """``(S,)`` int64 aligned with ``states`` (the closing state of an episode has action -1)."""
    starts: np.ndarray
    """``(W,)`` row in ``states`` of each window's first history state."""
    window_episode: np.ndarray
    """``(W,)`` episode id of each window."""
    history: int
    horizon: int

    @classmethod
    def build(cls, episode_id: np.ndarray, state: np.ndarray, next_state: np.ndarray, action: np.ndarray,
              history: int, horizon: int, allow_empty: bool = False) -> SequenceWindows:
        """Windows from transition columns sorted by (episode_id, step).

        ConfigError when no episode is long enough for a window, unless ``allow_empty``.
        """
        if history < 1 or horizon < 1:
            raise ConfigError(f"history and horizon must be >= 1, got {history} and {horizon}")
        starts_tr = episode_starts(episode_id)
        lengths = np.diff(np.r_[starts_tr, len(episode_id)])
        n_ep = len(lengths)
        ends = starts_tr + lengths  # exclusive
        # states: per episode state[a:b] then next_state[b-1]; insert the closing state after each episode
        closing_rows = ends + np.arange(n_ep)  # positions of closing states in the packed array
        total = len(state) + n_ep
        states = np.empty((total, state.shape[1]), dtype=np.float32)
        actions = np.full(total, -1, dtype=np.int64)
        is_closing = np.zeros(total, dtype=bool)
        is_closing[closing_rows] = True
        states[~is_closing] = state
        states[is_closing] = next_state[ends - 1]
        actions[~is_closing] = action
        first_state = starts_tr + np.arange(n_ep)  # packed row of each episode's first state
        per_ep = np.maximum(lengths - history - horizon + 2, 0)
        if per_ep.sum() == 0 and not allow_empty:
            raise ConfigError(f"no episode is long enough for history {history} + horizon {horizon}")
        ep_index = np.repeat(np.arange(n_ep), per_ep)
        offset = np.arange(per_ep.sum()) - np.repeat(np.cumsum(per_ep) - per_ep, per_ep)
        return cls(states, actions, first_state[ep_index] + offset, episode_id[starts_tr][ep_index],
                   history, horizon)

    @classmethod
    def concat(cls, parts: list[SequenceWindows]) -> SequenceWindows:
        """The windows of several sets back to back (their packed rows and transition rows in order).

        >>> ep = np.repeat([0, 1], [5, 3]); state = np.zeros((8, 20), np.float32)
        >>> w = SequenceWindows.build(ep, state, state, np.zeros(8, np.int64), 2, 2)
        >>> both = SequenceWindows.concat([w, w])
        >>> len(both), both.last_rows(np.arange(len(both))).tolist()
        (8, [1, 2, 3, 6, 9, 10, 11, 14])
        """
        if len({(p.history, p.horizon) for p in parts}) != 1:
            raise ConfigError("windows of different history or horizon cannot be joined")
        offsets = np.cumsum([0, *(len(p.states) for p in parts[:-1])])
        return cls(np.concatenate([p.states for p in parts]), np.concatenate([p.actions for p in parts]),
                   np.concatenate([p.starts + o for p, o in zip(parts, offsets, strict=True)]),
                   np.concatenate([p.window_episode for p in parts]), parts[0].history, parts[0].horizon)

    def __len__(self) -> int:
        return len(self.starts)

    def get(self, index: np.ndarray) -> WindowBatch:
        """The windows at ``index`` (any integer array), gathered in one indexing operation."""
        start = self.starts[index]
        hist = start[:, None] + np.arange(self.history)
        future = start[:, None] + self.history + np.arange(self.horizon)
        return WindowBatch(self.states[hist], self.actions[hist], self.states[future])

    def last_rows(self, index: np.ndarray) -> np.ndarray:
        """Transition row (in the columns :meth:`build` was given) of each window's last history state.

        >>> ep = np.repeat([0, 1], [5, 3]); state = np.zeros((8, 20), np.float32)
        >>> SequenceWindows.build(ep, state, state, np.zeros(8, np.int64), 2, 2).last_rows(np.arange(4))
        array([1, 2, 3, 6])
        """
        packed = self.starts[index] + self.history - 1
        closing = np.flatnonzero(self.actions < 0)  # one closing state after each episode
        return packed - np.searchsorted(closing, packed)

    def split(self, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Window indices of train/val/test, split by a seeded permutation of episode ids."""
        parts = split_episodes(np.unique(self.window_episode), fractions, seed)
        return tuple(np.flatnonzero(np.isin(self.window_episode, p)) for p in parts)  # type: ignore[return-value]


def split_episodes(episodes: np.ndarray, fractions: tuple[float, float, float], seed: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episode ids (sorted, unique) cut into train/val/test by a seeded permutation (unsorted parts).

    >>> [p.tolist() for p in split_episodes(np.arange(5), (0.6, 0.2, 0.2), seed=0)]
    [[2, 4, 3], [0], [1]]
    """
    if not abs(sum(fractions) - 1.0) <= 1e-9 or not all(f >= 0 for f in fractions):
        raise ConfigError(f"split fractions must be >= 0 and sum to 1, got {fractions}")
    order = np.random.default_rng(seed).permutation(episodes)
    cut = np.round(np.cumsum(fractions)[:2] * len(order)).astype(int)
    return tuple(np.split(order, cut))  # type: ignore[return-value]
