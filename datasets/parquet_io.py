"""The rollout files' Parquet layer: the Arrow schema, row groups on episode boundaries, bounded reads."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from safelane.core.definitions import STATE_DIM

from .errors import StoreError
from .schema import (
    ADDED_IN_2_2,
    COLUMN_ORDER,
    N_CANDIDATES,
    NULLABLE_COLUMNS,
    OPTIONAL_GROUPS,
    ORACLE_COLUMNS,
    RAGGED_COLUMNS,
    RENAMED_IN_2,
    SCALAR_COLUMNS,
    SCHEMA_VERSION,
    STRING_COLUMNS,
    VECTOR_COLUMNS,
    groups_of,
    is_missing,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass


ROW_GROUP_ROWS = 65_536
"""Target rows per Parquet row group (groups end on episode boundaries)."""


PARQUET_MAX_EXPANSION = 64
"""Most a store file's row groups may hold per byte of the file, in claimed uncompressed bytes and in
values (every list element counted), plus the slack below: rollout files hold about 3 bytes
and 1 value per byte, and a crafted file of a few KB that decodes to gigabytes (run-length encoded
zeros) is refused before it is decoded."""


PARQUET_SLACK_BYTES = 64 << 20
"""Claimed bytes allowed beyond :data:`PARQUET_MAX_EXPANSION` x the file's size."""


PARQUET_SLACK_VALUES = 1 << 20
"""Values allowed beyond :data:`PARQUET_MAX_EXPANSION` x the file's size (a value decodes to at most 8
bytes here, so a file decodes to at most about 512 bytes per byte plus 8 MB)."""


def arrow_schema(*groups: str | bool) -> pa.Schema:
    """The Arrow schema of a rollout file with the optional column ``groups``, versioned in its metadata.

    ``groups`` are names of :data:`~safelane.datasets.schema.OPTIONAL_GROUPS` (``arrow_schema(True)``
    is the oracle group, as before the groups had names).
    """
    chosen = {"oracle" if g is True else g for g in groups if g is not False}
    types = {name: pa.from_numpy_dtype(np.dtype(dtype)) for name, dtype in SCALAR_COLUMNS}
    types |= {name: pa.list_(pa.float32(), STATE_DIM) for name in VECTOR_COLUMNS}
    types |= {name: pa.list_(pa.float32()) for name in RAGGED_COLUMNS + ORACLE_COLUMNS[1:]}
    types |= {name: pa.string() for name in STRING_COLUMNS}
    types[ORACLE_COLUMNS[0]] = pa.float32()
    types |= {"cf_risk": pa.list_(pa.float32(), N_CANDIDATES), "policy_prob": pa.float32(),
              "cf_allowed": pa.list_(pa.bool_(), N_CANDIDATES)}
    names = COLUMN_ORDER + tuple(c for g, cols in OPTIONAL_GROUPS.items() if g in chosen for c in cols)
    return pa.schema([pa.field(n, types[n], nullable=n in NULLABLE_COLUMNS) for n in names],
                     metadata={"safelane.schema_version": SCHEMA_VERSION})


def upgrade_table(table: pa.Table) -> pa.Table:
    """A table read from a file of an older schema, in the current one (as :data:`ADDED_IN_2_2` says).

    Columns of schema 1.x are renamed; the columns 2.2 added are filled from what the file holds. A
    table of the current schema (or of none) is returned as it is, for the schema check to judge.
    """
    if any(name in RENAMED_IN_2 for name in table.schema.names):  # written with schema 1.x
        table = table.rename_columns([RENAMED_IN_2.get(n, n) for n in table.schema.names])
    names = table.schema.names
    if any(name in names for name in ADDED_IN_2_2) or "rule_violation" not in names \
            or "collision" not in names:
        return table
    collision = table.column("collision").combine_chunks()
    added = {
        "cost": pc.cast(table.column("rule_violation"), pa.float32()),
        "collision_cause": pc.if_else(collision, pa.scalar("unknown"), pa.scalar("none")),
        "ego_responsible": pa.nulls(table.num_rows, pa.bool_()),
        "collision_vehicle": pa.array(np.full(table.num_rows, -1, dtype=np.int16)),
    }
    for name, column in added.items():
        table = table.append_column(pa.field(name, column.type, nullable=name in NULLABLE_COLUMNS), column)
    optional = tuple(n for cols in OPTIONAL_GROUPS.values() for n in cols if n in names)
    return table.select([n for n in COLUMN_ORDER + optional if n in table.schema.names])


def rollout_schema_of(schema: pa.Schema) -> pa.Schema | None:
    """The rollout schema ``schema`` is (with the optional groups its columns name), or None."""
    expected = arrow_schema(*groups_of(schema.names))
    return expected if schema.equals(expected, check_metadata=False) else None


def _check_claimed_size(parquet: pq.ParquetFile, size: int, where: str) -> None:
    """Refuse a Parquet file whose row groups claim more than :data:`PARQUET_MAX_EXPANSION` x its size."""
    meta = parquet.metadata
    groups = [meta.row_group(i) for i in range(meta.num_row_groups)]
    claimed = sum(g.total_byte_size for g in groups)
    values = sum(g.column(j).num_values for g in groups for j in range(g.num_columns))
    if claimed > PARQUET_MAX_EXPANSION * size + PARQUET_SLACK_BYTES or \
            values > PARQUET_MAX_EXPANSION * size + PARQUET_SLACK_VALUES:
        raise StoreError(f"{where}: its row groups claim {claimed:,} bytes and {values:,} values "
                         f"uncompressed, more than {PARQUET_MAX_EXPANSION}x its {size:,} bytes (crafted or "
                         "corrupt); refused before decoding")


def _read_episodes(parquet: pq.ParquetFile, episodes: list[int]) -> pa.Table:
    """The rows of ``episodes``, decoding only the row groups whose id range can hold one."""
    column = parquet.schema_arrow.get_field_index("episode_id")
    groups = []
    for i in range(parquet.num_row_groups):
        stats = parquet.metadata.row_group(i).column(column).statistics if column >= 0 else None
        if stats is None or not stats.has_min_max or \
                any(stats.min <= e <= stats.max for e in episodes):
            groups.append(i)
    table = parquet.read_row_groups(groups) if groups else parquet.schema_arrow.empty_table()
    if column < 0:
        return table  # the schema check that follows refuses it
    return table.filter(pc.is_in(table.column("episode_id"), value_set=pa.array(episodes, pa.int64())))


def index_bytes(index: pa.Table) -> bytes:
    """A file's episode index as the bytes of a small Parquet file."""
    sink = pa.BufferOutputStream()
    pq.write_table(index, sink, compression="zstd")
    return sink.getvalue().to_pybytes()


def arrow_table(columns: dict[str, np.ndarray | list]) -> pa.Table:
    """Column arrays (ragged ones as ``(values, offsets)``) as an Arrow table of the rollout schema."""
    groups = groups_of(columns)
    return pa.Table.from_pydict(_arrow_columns(columns, groups), schema=arrow_schema(*groups))


def _row_groups(bounds: list[int]) -> list[tuple[int, int]]:
    """Group consecutive whole episodes into row groups of about ROW_GROUP_ROWS rows."""
    groups, start = [], bounds[0]
    for b in bounds[1:]:
        if b - start >= ROW_GROUP_ROWS:
            groups.append((start, b))
            start = b
    if bounds[-1] > start:
        groups.append((start, bounds[-1]))
    return groups


def _arrow_columns(columns: dict, groups: tuple[str, ...]) -> dict[str, pa.Array]:
    out = {}
    n = len(columns["episode_id"])
    if "counterfactual" in groups:
        for name, dtype in (("cf_risk", np.float32), ("cf_allowed", np.bool_)):
            rows = np.asarray(columns[name], dtype=dtype).reshape(n, N_CANDIDATES)
            out[name] = pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1)), N_CANDIDATES)
    if "propensity" in groups:
        out["policy_prob"] = pa.array(np.asarray(columns["policy_prob"], dtype=np.float32))
    if "oracle" in groups:
        out[ORACLE_COLUMNS[0]] = pa.array(np.asarray(columns[ORACLE_COLUMNS[0]], dtype=np.float32))
        for name in ORACLE_COLUMNS[1:]:
            rows = np.asarray(columns[name], dtype=np.float32).reshape(len(columns["episode_id"]), -1)
            out[name] = pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1)), rows.shape[1]) \
                .cast(pa.list_(pa.float32()))
    for name, dtype in SCALAR_COLUMNS:
        if name in NULLABLE_COLUMNS:  # None, pandas' NA or NaN (unknown) is null
            values = [None if is_missing(v) else bool(v) for v in columns[name]]
            out[name] = pa.array(values, type=pa.from_numpy_dtype(np.dtype(dtype)))
        else:
            out[name] = pa.array(np.asarray(columns[name], dtype=dtype))
    for name in STRING_COLUMNS:
        out[name] = pa.array(np.asarray(columns[name], dtype=object).tolist(), type=pa.string())
    for name in VECTOR_COLUMNS:
        flat = np.ascontiguousarray(columns[name], dtype=np.float32).reshape(-1)
        out[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat), STATE_DIM)
    for name in RAGGED_COLUMNS:
        values, offsets = columns[name]
        out[name] = pa.ListArray.from_arrays(pa.array(np.asarray(offsets, dtype=np.int32)),
                                             pa.array(np.asarray(values, dtype=np.float32)))
    return out
