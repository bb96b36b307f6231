"""The MCAP export's messages, encoded a batch of rows at a time.

The per-row path of :mod:`safelane.datasets.mcap` builds a dict, a :class:`~safelane.core.scene.Scene`
and a tree of protobuf objects for every transition (about 4,000 transitions/s). Here a batch's columns
are checked and converted at once (numpy), the boxes and roles of all its scenes are found together,
and the protobuf messages are spliced from bytes made once per export: every cube has the same wire
layout (its size and colour are constants of its role; only its centre varies), so a batch's cubes are
one ``uint8`` array with the centres written in. The result decodes to the same messages as the per-row
path's (``tests/datasets/test_mcap_batch.py`` decodes both); the bytes differ only where a coordinate
is exactly 0.0, which protobuf omits and this writes.

A frame this path cannot vouch for (a missing value, a wrong length, a number out of range, an
unusual dtype) is left to the per-row path, which names the first bad row as before.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import orjson

from safelane.core.definitions import EGO_Y, SLOTS, slot_index
from safelane.core.scene import EGO, HIT, OBSERVED, TRAFFIC

from .schema import ADDED_IN_2_2, CAUSE_NAMES, is_missing

BATCH_ROWS: Final = 4096
"""Rows encoded together (bounds the memory of the encoded messages)."""

SENSING_RANGE_M: Final = 100.0
"""A state slot at or beyond this ``|dx|`` is empty (the scene's default range)."""

_SCENE_INFO: Final = ("episode_id", "step", "policy_action", "action", "reward", "override",
                      "collision_cause", "ego_responsible")
"""Step fields shown as the scene entity's metadata (as the per-row path does)."""
_FEW_VALUES: Final = ("policy_action", "action", "override", "collision_cause", "ego_responsible")
"""Those with a handful of values: their metadata entries are made once per value."""

_SLOT_DX = np.array([slot_index(s, "dx") for s in SLOTS])
_SLOT_DY = np.array([slot_index(s, "dy") for s in SLOTS])
CENTRE_MARKS: Final = (1.2345678901234567e-300, 7.654321098765432e-299)
"""(x, y) centre of the template cubes: values no real centre has, found again in the template's bytes."""


# --- protobuf wire format ---------------------------------------------------------------------------

def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


_SMALL_VARINTS: Final = [_encode_varint(v) for v in range(1 << 14)]
"""The varints of 0 .. 16383 (every length and tag written here but a whole entity's)."""


def _varint(value: int) -> bytes:
    return _SMALL_VARINTS[value] if value < 16384 else _encode_varint(value)


def _delimited(number: int, payload: bytes) -> bytes:
    """Field ``number`` holding ``payload`` (a message or a string)."""
    return _SMALL_VARINTS[number << 3 | 2] + _varint(len(payload)) + payload


def _timestamp_field(log_time: int) -> bytes:
    """Field 1, a ``google.protobuf.Timestamp`` (zero parts omitted, as protobuf does)."""
    seconds, nanos = divmod(log_time, 1_000_000_000)
    body = (b"\x08" + _varint(seconds) if seconds else b"") + (b"\x10" + _varint(nanos) if nanos else b"")
    return _delimited(1, body)


_UNIT_QUATERNION: Final = b"\x21" + struct.pack("<d", 1.0)
"""``Quaternion(w=1.0)`` (x, y, z are zero, so absent)."""


@dataclass(frozen=True)
class SceneTemplates:
    """What every scene and transform of one export shares, serialized once."""

    cubes: np.ndarray
    """``(len(ROLES), L)`` bytes of a ``cubes`` field per role's colour, the centre to be written in."""
    x_offset: int
    """Offset of the centre's x (a little-endian double) inside a cube's bytes."""
    y_offset: int
    """Offset of its y."""
    entity_ids: bytes
    """``frame_id`` and ``id`` of the scene entity."""
    lanes: bytes
    """The ``lines`` fields (the lane boundaries)."""
    tf_frames: bytes
    """``parent_frame_id`` and ``child_frame_id`` of a transform."""

    @classmethod
    def build(cls, role_cubes: list[bytes], lanes: list[bytes], scene_frame: str, world_frame: str,
              entity_id: str = "road") -> SceneTemplates:
        """The templates, from the caller's serialized protobuf objects.

        Args:
            role_cubes: each role's ``CubePrimitive`` (in role order), centred at :data:`CENTRE_MARKS`.
            lanes: the lane boundaries' ``LinePrimitive`` messages.
            scene_frame: the scene entity's frame (and the transform's child).
            world_frame: the transform's parent frame.
            entity_id: the scene entity's id.
        """
        blobs = [_delimited(8, cube) for cube in role_cubes]
        x_mark, y_mark = (struct.pack("<d", mark) for mark in CENTRE_MARKS)
        offsets = {(len(b), b.find(x_mark), b.find(y_mark)) for b in blobs}
        if len(offsets) != 1 or min(next(iter(offsets))) < 0:  # pragma: no cover - a colour with a 0.0
            raise AssertionError("role cubes do not share one wire layout")
        _, x_offset, y_offset = offsets.pop()
        return cls(cubes=np.frombuffer(b"".join(blobs), dtype=np.uint8).reshape(len(blobs), -1),
                   x_offset=x_offset, y_offset=y_offset,
                   entity_ids=_delimited(2, scene_frame.encode()) + _delimited(3, entity_id.encode()),
                   lanes=b"".join(_delimited(11, line) for line in lanes),
                   tf_frames=_delimited(2, world_frame.encode()) + _delimited(3, scene_frame.encode()))


# --- the columns of a batch, checked and converted --------------------------------------------------

_INT_RANGES: Final = {"episode_id": (-(2**63), 2**63 - 1), "step": (0, 2**31 - 1),
                      "seed": (-(2**63), 2**63 - 1), "n_traffic": (0, 2**15 - 1),
                      "collision_vehicle": (-1, 2**15 - 1),
                      "policy_action": (0, 7), "action": (0, 7)}
_FLOATS: Final = ("reward", "ego_y", "ego_v", "cost")
_BOOLS: Final = ("terminated", "truncated", "collision", "override", "rule_violation")
_F32_MAX: Final = float(np.finfo(np.float32).max)


@dataclass
class Rows:
    """A batch's values: JSON-ready lists per column, and the arrays the scenes are drawn from."""

    lists: dict[str, list]
    """Column -> Python values, in the per-row path's record types (ints, bools, float64-widened floats)."""
    ego_y: np.ndarray
    """``(n,)`` the ego's lateral position [m] (float64 of the stored float32)."""
    state: np.ndarray
    """``(n, 20)`` the physical states (float64 of the stored float32)."""
    traffic_dx: np.ndarray
    """Every row's traffic positions relative to the ego, one after another [m]."""
    traffic_y: np.ndarray
    """Their lateral positions [m]."""
    traffic_offsets: np.ndarray
    """``(n + 1,)`` start of each row's traffic in the flat ``traffic_*`` arrays."""
    collision: np.ndarray
    """``(n,)`` the step ends in a collision."""
    collision_vehicle: np.ndarray
    """``(n,)`` index of the traffic vehicle hit in its row (-1: none)."""


def _ints(values: np.ndarray, low: int, high: int) -> list[int] | None:
    if values.dtype.kind not in "iu" or (len(values) and (values.min() < low or values.max() > high)):
        return None
    return values.tolist()


def _floats(values: np.ndarray) -> list[float] | None:
    if values.dtype.kind not in "fiu":
        return None
    with np.errstate(over="ignore", invalid="ignore"):
        as32 = values.astype(np.float32)
    if not np.isfinite(as32).all() or (np.abs(as32) > _F32_MAX).any():
        return None
    return as32.astype(np.float64).tolist()


def _vectors(values: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Flat float32 values and row offsets of a column of 1-D arrays (each of ``lengths``), or None."""
    try:
        sizes = np.fromiter((len(v) for v in values), dtype=np.int64, count=len(values))
        flat = np.concatenate([np.asarray(v) for v in values]) if len(values) else np.zeros(0)
    except (TypeError, ValueError):
        return None
    if flat.dtype.kind not in "fiu" or flat.ndim != 1 or not np.array_equal(sizes, lengths):
        return None
    with np.errstate(over="ignore", invalid="ignore"):
        flat32 = flat.astype(np.float32)
    if not np.isfinite(flat32).all():
        return None
    return flat32, np.concatenate([[0], np.cumsum(sizes)])


def _split(flat: np.ndarray, offsets: np.ndarray) -> list[list[float]]:
    values = flat.astype(np.float64).tolist()
    return [values[a:b] for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True)]


def rows(columns: dict[str, np.ndarray]) -> Rows | None:
    """The batch's :class:`Rows`, or None where a value needs the per-row path's checks."""
    n = len(columns["episode_id"])
    lists: dict[str, list] = {}
    for name, values in columns.items():
        if name in _INT_RANGES:
            lists[name] = _ints(values, *_INT_RANGES[name])
        elif name in _FLOATS:
            lists[name] = _floats(values)
        elif name in _BOOLS:
            lists[name] = values.tolist() if values.dtype == np.bool_ else None
        elif name == "collision_cause":
            ok = values.dtype == object and np.isin(values, CAUSE_NAMES).all()
            lists[name] = values.tolist() if ok else None
        elif name == "ego_responsible":
            lists[name] = [None if is_missing(v) else bool(v) for v in values.tolist()]
        if lists.get(name, ()) is None:
            return None
    if any(name not in columns for name in ADDED_IN_2_2):  # a frame of an older version, filled as before
        lists["cost"] = [float(v) for v in lists["rule_violation"]]
        lists["collision_cause"] = ["unknown" if c else "none" for c in lists["collision"]]
        lists["ego_responsible"] = [None] * n
        lists["collision_vehicle"] = [-1] * n
    vectors = {name: _vectors(columns[name], np.full(n, 20)) for name in ("state", "next_state")}
    n_traffic = np.asarray(lists["n_traffic"], dtype=np.int64)
    ragged = {name: _vectors(columns[name], n_traffic) for name in ("traffic_dx", "traffic_y", "traffic_v")}
    if any(v is None for v in (*vectors.values(), *ragged.values())):
        return None
    for name, (flat, _) in vectors.items():
        lists[name] = flat.astype(np.float64).reshape(n, 20).tolist()
    for name, (flat, offsets) in ragged.items():
        lists[name] = _split(flat, offsets)
    order = [*columns, *(name for name in lists if name not in columns)]
    return Rows(lists={name: lists[name] for name in order},
                ego_y=np.asarray(lists["ego_y"]), state=vectors["state"][0].astype(np.float64).reshape(n, 20),
                traffic_dx=ragged["traffic_dx"][0].astype(np.float64),
                traffic_y=ragged["traffic_y"][0].astype(np.float64), traffic_offsets=ragged["traffic_dx"][1],
                collision=np.asarray(lists["collision"], dtype=bool),
                collision_vehicle=np.asarray(lists["collision_vehicle"], dtype=np.int64))


# --- the messages -----------------------------------------------------------------------------------

def step_messages(batch: Rows) -> list[bytes]:
    """The JSON step record of every row (orjson: the shortest decimal of each float64, as ``json``'s)."""
    names = list(batch.lists)
    return [orjson.dumps(dict(zip(names, values, strict=True)))
            for values in zip(*batch.lists.values(), strict=True)]


def _cube_order(batch: Rows) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every scene's boxes in the per-row order (the ego, then the drawn traffic in the row's order).

    Returns each box's centre x, centre y and role colour (an index of ``ROLES``), and the ``(n + 1,)``
    start of each row's boxes.
    """
    n, offsets = len(batch.ego_y), batch.traffic_offsets
    row_of = np.repeat(np.arange(n), np.diff(offsets))
    drawn = np.isfinite(batch.traffic_dx) & np.isfinite(batch.traffic_y)
    kept = np.flatnonzero(drawn)
    kept_row, counts = row_of[kept], np.bincount(row_of[kept], minlength=n)
    starts = np.concatenate([[0], np.cumsum(counts)])
    rank = np.arange(len(kept)) - starts[kept_row]
    roles = np.full(len(kept), TRAFFIC, dtype=np.int64)
    _mark_observed(batch, kept, kept_row, rank, counts, roles)
    hit = batch.collision[kept_row] & (kept - offsets[kept_row] == batch.collision_vehicle[kept_row])
    roles[hit & (batch.collision_vehicle[kept_row] >= 0)] = HIT
    box_starts = np.arange(n + 1) + starts
    x, y = np.zeros(box_starts[-1]), np.zeros(box_starts[-1])
    colour = np.empty(box_starts[-1], dtype=np.int64)
    ego = box_starts[:-1]
    y[ego], colour[ego] = batch.ego_y, np.where(batch.collision, HIT, EGO)
    traffic = ego[kept_row] + 1 + rank
    x[traffic], y[traffic], colour[traffic] = batch.traffic_dx[kept], batch.traffic_y[kept], roles
    return x, y, colour, box_starts


def _mark_observed(batch: Rows, kept, kept_row, rank, counts, roles) -> None:
    """Mark, as :func:`~safelane.core.scene.observed_vehicles` does, the vehicle each state slot sees."""
    n, width = len(batch.ego_y), int(counts.max(initial=0))
    if width == 0:
        return
    dx = np.full((n, width), np.inf)
    y = np.full((n, width), np.inf)
    dx[kept_row, rank], y[kept_row, rank] = batch.traffic_dx[kept], batch.traffic_y[kept]
    slot_dx = batch.state[:, _SLOT_DX]
    slot_y = batch.state[:, [EGO_Y]] + batch.state[:, _SLOT_DY]
    with np.errstate(invalid="ignore"):
        distance = np.abs(dx[:, None, :] - slot_dx[:, :, None]) + np.abs(y[:, None, :] - slot_y[:, :, None])
        seen = np.isfinite(slot_dx) & (np.abs(slot_dx) < SENSING_RANGE_M) & (counts[:, None] > 0)
    nearest = np.argmin(distance, axis=2)  # the first minimum (or the first NaN), as np.argmin per row
    observed = np.zeros((n, width), dtype=bool)
    rows_seen, slots_seen = np.nonzero(seen)
    observed[rows_seen, nearest[rows_seen, slots_seen]] = True
    roles[observed[kept_row, rank]] = OBSERVED


def _key_value(key: str, value: Any) -> bytes:
    """A ``metadata`` field (a ``KeyValuePair``) of ``key`` and ``str(value)``."""
    return _delimited(6, _delimited(1, key.encode()) + _delimited(2, str(value).encode()))


def _metadata(batch: Rows) -> list[bytes]:
    """Every row's ``metadata`` fields."""
    columns = []
    for key in _SCENE_INFO:
        values = batch.lists[key]
        if key in _FEW_VALUES:
            table = {v: _key_value(key, v) for v in set(values)}
            columns.append([table[v] for v in values])
        else:
            columns.append([_key_value(key, v) for v in values])
    return [b"".join(parts) for parts in zip(*columns, strict=True)]


def scene_messages(batch: Rows, templates: SceneTemplates, log_times: list[int],
                   label_text: Callable[[str, bool | None, float], bytes]) -> list[bytes]:
    """The ``foxglove.SceneUpdate`` of every row.

    ``label_text(cause, ego_responsible, ego_y_m)`` is the serialized ``TextPrimitive`` above the ego on
    a collision (the caller's protobuf objects).
    """
    x, y, colour, box_starts = _cube_order(batch)
    cubes = templates.cubes[colour]
    cubes[:, templates.x_offset:templates.x_offset + 8] = x.astype("<f8").view(np.uint8).reshape(-1, 8)
    cubes[:, templates.y_offset:templates.y_offset + 8] = y.astype("<f8").view(np.uint8).reshape(-1, 8)
    blob, size = cubes.tobytes(), cubes.shape[1]
    metadata, out = _metadata(batch), []
    for i, t in enumerate(log_times):
        text = b""
        if batch.collision[i]:
            label = label_text(batch.lists["collision_cause"][i], batch.lists["ego_responsible"][i],
                               float(batch.ego_y[i]))
            text = _delimited(13, label)
        entity = b"".join((_timestamp_field(t), templates.entity_ids, metadata[i],
                           blob[box_starts[i] * size:box_starts[i + 1] * size], templates.lanes, text))
        out.append(_delimited(2, entity))
    return out


def transform_messages(templates: SceneTemplates, x_m: list[float], log_times: list[int]) -> list[bytes]:
    """The ``foxglove.FrameTransform`` (``world`` -> ``ego``) of every row."""
    rotation = _delimited(5, _UNIT_QUATERNION)
    return [b"".join((_timestamp_field(t), templates.tf_frames,
                      _delimited(4, b"\x09" + struct.pack("<d", x) if x else b""), rotation))
            for x, t in zip(x_m, log_times, strict=True)]
