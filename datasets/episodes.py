"""The episode index: one row per episode of a data file, written beside it when it is published.

Each data file ``files/<sha>.parquet`` of a version has an index ``index/<sha'>.parquet`` (named by
its own sha256, which the file's manifest entry records as ``index_sha256``). A version's index,
:meth:`safelane.datasets.store.DatasetStore.episodes`, is its files' indexes back to back with the
file's position in the manifest: what windows, ``datasets filter``/``split``, ``export-mcap
--episodes`` and sampling read instead of the transitions. Files published before the index existed
have none; their index is computed from the file when asked for.

>>> import pyarrow as pa
>>> t = pa.table({"episode_id": [4, 4, 9], "reward": [1.0, 2.0, 0.5], "collision": [False, False, True],
...               "override": [True, False, False], "rule_violation": [False, True, True],
...               "seed": [7, 7, 8], "n_traffic": pa.array([3, 3, 5], pa.int16()),
...               "terminated": [False, False, True], "truncated": [False, True, False],
...               "ego_responsible": [None, None, True]})
>>> index_of(t).select(["episode_id", "row_start", "length", "return", "collision"]).to_pylist()[1]
{'episode_id': 9, 'row_start': 2, 'length': 1, 'return': 0.5, 'collision': True}
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from safelane.core.episode import episode_starts

INDEX_FIELDS: tuple[tuple[str, pa.DataType, str], ...] = (
    ("episode_id", pa.int64(), "the episode's id in the version"),
    ("row_start", pa.int64(), "its first row in the file"),
    ("length", pa.int32(), "its transitions (rows row_start .. row_start + length - 1)"),
    ("return", pa.float64(), "sum of its rewards"),
    ("collision", pa.bool_(), "whether it ended in a collision"),
    ("responsible_collision", pa.bool_(), "whether the ego was responsible for that collision (false when "
                                          "unknown, in files before schema 2.2)"),
    ("overrides", pa.int32(), "steps where the shield overrode the policy"),
    ("violations", pa.int32(), "steps that violated the safety rule"),
    ("terminated", pa.bool_(), "ended by a termination (a collision or leaving the road), not a time limit"),
    ("seed", pa.int64(), "the environment seed of its reset"),
    ("n_traffic", pa.int16(), "vehicles beside the ego"),
)
"""(name, type, meaning) of each column of a file's index."""
INDEX_SCHEMA = pa.schema([pa.field(name, kind, nullable=False) for name, kind, _ in INDEX_FIELDS])
"""The Arrow schema of a file's index."""
VERSION_SCHEMA = pa.schema([pa.field("file", pa.int32(), nullable=False), *INDEX_SCHEMA])
"""The schema of a version's index: ``file`` is the data file's position in the manifest."""
SOURCE_COLUMNS = ("episode_id", "reward", "collision", "override", "rule_violation", "seed", "n_traffic",
                  "terminated", "truncated", "ego_responsible")
"""Columns of a data file the index is computed from."""


def index_of(table: pa.Table) -> pa.Table:
    """The index of one data file's rows (whole episodes, contiguous, in file order)."""
    episode = table.column("episode_id").to_numpy()
    starts = episode_starts(episode)
    lengths = np.diff(np.r_[starts, len(episode)])
    last = starts + lengths - 1

    def per_episode_sum(name: str, dtype) -> np.ndarray:
        values = table.column(name).to_numpy(zero_copy_only=False).astype(dtype)
        return np.add.reduceat(values, starts) if len(starts) else np.zeros(0, dtype)

    def at(name: str, rows: np.ndarray) -> np.ndarray:
        return table.column(name).to_numpy(zero_copy_only=False)[rows]

    responsible = pc.fill_null(table.column("ego_responsible"), False).to_numpy(zero_copy_only=False)
    collision = at("collision", last).astype(bool)
    columns = {
        "episode_id": episode[starts], "row_start": starts, "length": lengths,
        "return": per_episode_sum("reward", np.float64), "collision": collision,
        "responsible_collision": collision & responsible[last].astype(bool),
        "overrides": per_episode_sum("override", np.int64),
        "violations": per_episode_sum("rule_violation", np.int64),
        "terminated": at("terminated", last).astype(bool), "seed": at("seed", starts),
        "n_traffic": at("n_traffic", starts),
    }
    return pa.table({name: pa.array(np.asarray(columns[name]), kind) for name, kind, _ in INDEX_FIELDS},
                    schema=INDEX_SCHEMA)


def index_problems(index: pa.Table, rows: int, episodes: int) -> list[str]:
    """What is wrong with a file's index against the rows and episodes its manifest entry records.

    The episodes must tile the file: row ranges back to back from 0, lengths >= 1, ids distinct.
    """
    if index.schema != INDEX_SCHEMA:
        return ["its columns differ from the episode index schema"]
    start = index.column("row_start").to_numpy()
    length = index.column("length").to_numpy()
    problems = []
    if index.num_rows != episodes:
        problems.append(f"{index.num_rows} episodes, manifest says {episodes}")
    if (length < 1).any() or not np.array_equal(start, np.r_[0, np.cumsum(length)[:-1]][:len(start)]) \
            or int(length.sum()) != rows:
        problems.append(f"its row ranges do not tile the file's {rows} rows")
    if len(np.unique(index.column("episode_id").to_numpy())) != index.num_rows:
        problems.append("an episode id appears twice")
    return problems


def with_file_column(index: pa.Table, position: int) -> pa.Table:
    """A file's index with the ``file`` column (its position in the manifest) first."""
    return index.add_column(0, pa.field("file", pa.int32(), nullable=False),
                            pa.array(np.full(index.num_rows, position, np.int32)))


def empty_version_index() -> pa.Table:
    """The index of a version without episodes."""
    return VERSION_SCHEMA.empty_table()


def index_summary(index: pa.Table) -> dict:
    """Per-episode figures of a version's index: counts, lengths, returns, outcomes and ranges."""
    if index.num_rows == 0:
        return {"episodes": 0}
    col = {name: index.column(name).to_numpy() for name in
           ("length", "return", "collision", "responsible_collision", "overrides", "n_traffic", "seed")}
    return {"episodes": index.num_rows, "length_mean": float(col["length"].mean()),
            "length_min": int(col["length"].min()), "length_max": int(col["length"].max()),
            "return_mean": float(col["return"].mean()), "return_min": float(col["return"].min()),
            "return_max": float(col["return"].max()), "collision_episodes": int(col["collision"].sum()),
            "responsible_collision_episodes": int(col["responsible_collision"].sum()),
            "episodes_with_overrides": int((col["overrides"] > 0).sum()),
            "n_traffic_range": [int(col["n_traffic"].min()), int(col["n_traffic"].max())],
            "seed_range": [int(col["seed"].min()), int(col["seed"].max())]}
