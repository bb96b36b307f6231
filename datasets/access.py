"""A dataset version from Python: its episodes (an iterator and a seeded sampler) and its tables.

:func:`open_dataset` resolves a version once (``name`` means its newest) on a local or ``s3://`` store
and returns a :class:`DatasetVersion`; like Minari's datasets it iterates and samples whole episodes,
each an :class:`Episode` with the observations the env's agent sees (normalized) beside the physical
states the store holds. Every read is hash-verified, as for the commands.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from safelane.core.checks import check_range
from safelane.core.definitions import STATE_DIM
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states

from .opening import open_store
from .store import DatasetStore, Version

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pyarrow as pa

EPISODES_PER_READ = 64
"""Episodes read per request while iterating (memory stays at that many episodes)."""


@dataclass(frozen=True)
class Episode:
    """One episode of a version: ``T`` transitions, ``T + 1`` states."""

    episode_id: int
    """Its id in the version."""
    seed: int
    """The simulator seed it was recorded from (``reset(seed=...)`` replays its start)."""
    states: np.ndarray
    """``(T + 1, 20)`` float32 physical states (m, m/s): each step's state, then the last next state."""
    observations: np.ndarray
    """``(T + 1, 20)`` float32: the same, normalized as the env's agent sees them."""
    actions: np.ndarray
    """``(T,)`` int64 executed actions (after the shield)."""
    policy_actions: np.ndarray
    """``(T,)`` int64 actions the policy chose (they differ where the shield overrode)."""
    rewards: np.ndarray
    """``(T,)`` float32 rewards."""
    costs: np.ndarray
    """``(T,)`` float32 costs (1 per static-rule violation by default)."""
    terminated: bool
    """The episode ended in a collision."""
    truncated: bool
    """The episode reached its step limit."""

    def __len__(self) -> int:
        return len(self.actions)


class DatasetVersion:
    """A resolved version of a store, read on demand.

    Args:
        store: the store.
        version: the version (from :meth:`DatasetStore.version`).
    """

    def __init__(self, store: DatasetStore, version: Version) -> None:
        self.store, self.version = store, version
        self._index: pa.Table | None = None

    def __repr__(self) -> str:
        return f"DatasetVersion({self.ident!r}, {len(self)} episodes, store={self.store.uri!r})"

    @property
    def ident(self) -> str:
        """The concrete ``name@vN``."""
        return str(self.version.ident)

    @property
    def highway(self) -> HighwayConfig:
        """The highway config the version was recorded on."""
        return self.version.manifest.highway()

    @property
    def provenance(self) -> dict[str, Any]:
        """What the version came from (its manifest's provenance)."""
        return self.version.manifest.provenance

    @property
    def episode_ids(self) -> np.ndarray:
        """Every episode id, in file order."""
        if self._index is None:
            self._index = self.store.episodes(self.version)
        return self._index.column("episode_id").to_numpy()

    def __len__(self) -> int:
        return int(self.version.manifest.episodes)

    def iterate_episodes(self, episode_ids: list[int] | np.ndarray | None = None) -> Iterator[Episode]:
        """The episodes (all, or ``episode_ids`` in that order), read a few at a time."""
        ids = self.episode_ids if episode_ids is None else np.asarray(episode_ids, dtype=np.int64)
        for start in range(0, len(ids), EPISODES_PER_READ):
            chunk = [int(e) for e in ids[start:start + EPISODES_PER_READ]]
            by_id = _episodes(self.store.read_table(self.version, episodes=chunk), self.highway)
            yield from (by_id[e] for e in chunk)

    def sample_episodes(self, n: int, seed: int | None = None) -> list[Episode]:
        """``n`` distinct episodes drawn uniformly (reproducible for a given ``seed``)."""
        check_range(f"n ({self.ident} has {len(self)} episodes)", n, at_least=0, at_most=len(self))
        chosen = np.random.default_rng(seed).choice(self.episode_ids, size=n, replace=False)
        return list(self.iterate_episodes(chosen))

    def to_arrow(self) -> pa.Table:
        """Every transition row as one Arrow table (the rollout schema, docs/datasets.md)."""
        return self.store.read_table(self.version)

    def to_pandas(self):
        """Every transition row as a pandas DataFrame."""
        return self.to_arrow().to_pandas()

    def to_polars(self):
        """Every transition row as a polars DataFrame (polars must be installed)."""
        import polars as pl

        return pl.from_arrow(self.to_arrow())


def _episodes(table: pa.Table, highway: HighwayConfig) -> dict[int, Episode]:
    """The episodes of rows sorted or not, by id."""
    cols = {name: table.column(name).to_numpy(zero_copy_only=False) for name in
            ("episode_id", "step", "seed", "action", "policy_action", "reward", "cost", "terminated",
             "truncated")}
    order = np.lexsort((cols["step"], cols["episode_id"]))
    cols = {k: v[order] for k, v in cols.items()}
    state = _vectors(table, "state")[order]
    next_state = _vectors(table, "next_state")[order]
    ids, starts = np.unique(cols["episode_id"], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    out = {}
    for e, a, b in zip(ids.tolist(), starts.tolist(), ends.tolist(), strict=True):
        states = np.concatenate([state[a:b], next_state[b - 1:b]])
        out[e] = Episode(e, int(cols["seed"][a]), states,
                         normalize_states(states, highway).astype(np.float32),
                         cols["action"][a:b].astype(np.int64), cols["policy_action"][a:b].astype(np.int64),
                         cols["reward"][a:b].astype(np.float32), cols["cost"][a:b].astype(np.float32),
                         bool(cols["terminated"][b - 1]), bool(cols["truncated"][b - 1]))
    return out


def _vectors(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).combine_chunks().flatten().to_numpy().astype(np.float32).reshape(-1, STATE_DIM)


def open_dataset(dataset: str, store: str | None = None) -> DatasetVersion:
    """A version of a store (``name@vN``, or ``name`` for its newest), resolved once.

    Args:
        dataset: the version.
        store: a directory or ``s3://bucket/prefix``; defaults as for the commands
            (``$SAFELANE_STORE``, else ``./data``).
    """
    opened = open_store(store)
    return DatasetVersion(opened, opened.version(dataset))
