"""MCAP export and import of rollout datasets, so that Foxglove can play a rollout.

One file holds two channels:

* :data:`STEP_TOPIC`: one JSON message per transition (schema :data:`STEP_SCHEMA_NAME`, described by
  :data:`STEP_JSON_SCHEMA`) carrying every column of the row. This is the channel that
  :func:`import_mcap` reads back, exactly: float32 values are written as the shortest decimal of
  their float64 widening, which parses back to the same float32 bits.
* :data:`SCENE_TOPIC`: one ``foxglove.SceneUpdate`` (protobuf) per transition drawing the
  :class:`~safelane.core.scene.Scene` of the step in the ``ego`` frame (the one the env's renderer
  draws): lane boundaries, the ego box at ``x = 0``, one box per traffic vehicle (the six the agent
  observes lighter). On a step that ends in a collision the ego and the vehicle it hits are red and
  a label above the ego names the collision's cause and whether the ego was responsible.
* :data:`TF_TOPIC`: one ``foxglove.FrameTransform`` per transition placing the ``ego`` frame in the
  ``world`` frame (``x`` = distance the ego has driven in its episode), so the 3D panel can follow
  the ego or watch it drive by.
* :data:`PREDICTED_TOPIC` (when the export is given predictions): one ``SceneUpdate`` per transition
  with the predictor's k-step futures as translucent boxes.

Message ``log_time`` is ``start_time_ns`` plus the global step index times the step length, so
episodes play one after another at real speed from a real date (the dataset's creation time by
default). A metadata record named ``"safelane"`` names the dataset, the format, the number of steps,
the start time and step length, and carries the source version's provenance (JSON), which
:func:`import_mcap` returns and ``import-mcap`` keeps. :func:`foxglove_layout` is a Foxglove layout
for these topics. The heavy packages (``mcap``, ``mcap_protobuf``, ``foxglove_schemas_protobuf``)
are imported inside the functions that use them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import secrets
import struct
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from safelane.core.errors import ConfigError, SafelaneError
from safelane.core.scene import GHOST, ROLE_COLORS, ROLES, VEHICLE_SIZE_M, Scene, build_scene, lane_lines

from .mcap_batch import (
    BATCH_ROWS,
    CENTRE_MARKS,
    Rows,
    SceneTemplates,
    rows,
    scene_messages,
    step_messages,
    transform_messages,
)
from .schema import ADDED_IN_2_2, CAUSE_NAMES, COLUMN_ORDER, RENAMED_IN_2, is_missing

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pandas as pd

STEP_TOPIC: Final = "/safelane/step"
"""Topic of the JSON step messages (the rows of the dataset)."""

SCENE_TOPIC: Final = "/safelane/scene"
"""Topic of the ``foxglove.SceneUpdate`` messages (one 3D scene per step)."""

TF_TOPIC: Final = "/tf"
"""Topic of the ``foxglove.FrameTransform`` messages (``world`` -> ``ego``, one per step)."""

PREDICTED_TOPIC: Final = "/safelane/predicted"
"""Topic of the predictor's futures (a ``foxglove.SceneUpdate`` per step), when exported."""

WORLD_FRAME_ID: Final = "world"
"""Parent frame of the ego frame: fixed to the road at the episode's start."""

STEP_SCHEMA_NAME: Final = "safelane.Step"
"""Schema name of the step channel."""

FORMAT: Final = "safelane.mcap/1"
"""Value of the ``format`` key of the ``safelane`` metadata record."""

METADATA_NAME: Final = "safelane"
"""Name of the MCAP metadata record written by :func:`export_mcap`."""

STATE_LEN: Final = 20
"""Length of ``state`` and ``next_state`` (ego_y, ego_v, then (dx, dv, dy) for six slots)."""

N_ACTIONS: Final = 8
"""Actions are integers in ``0 .. N_ACTIONS - 1``."""

STEP_NS: Final = 1_000_000_000
"""Log-time spacing of consecutive steps [ns]."""

ROAD_HALF_LENGTH_M: Final = 120.0
"""Lane boundaries are drawn from ``x = -ROAD_HALF_LENGTH_M`` to ``x = +ROAD_HALF_LENGTH_M``."""

SCENE_FRAME_ID: Final = "ego"
"""Frame of the scene entities: x along the road relative to the ego, y lateral, z up."""

_INT_FIELDS: Final = {  # name: (dtype, lowest, highest)
    "episode_id": ("int64", -(2**63), 2**63 - 1),
    "step": ("int32", 0, 2**31 - 1),
    "seed": ("int64", -(2**63), 2**63 - 1),
    "n_traffic": ("int16", 0, 2**15 - 1),
    "collision_vehicle": ("int16", -1, 2**15 - 1),
    "policy_action": ("int8", 0, N_ACTIONS - 1),
    "action": ("int8", 0, N_ACTIONS - 1),
}
_FLOAT_FIELDS: Final = ("reward", "ego_y", "ego_v", "cost")
_BOOL_FIELDS: Final = ("terminated", "truncated", "collision", "override", "rule_violation")
_VECTOR_FIELDS: Final = ("state", "next_state")
_RAGGED_FIELDS: Final = ("traffic_dx", "traffic_y", "traffic_v")

COLUMNS: Final = COLUMN_ORDER
"""Columns of the frames that :func:`export_mcap` takes and :func:`import_mcap` returns, in order
(the rollout schema's column order)."""

_DTYPES: Final = {**{k: v[0] for k, v in _INT_FIELDS.items()}, **dict.fromkeys(_FLOAT_FIELDS, "float32"),
                  **dict.fromkeys(_BOOL_FIELDS, "bool"), "ego_responsible": "boolean",
                  "collision_cause": "object",
                  **dict.fromkeys(_VECTOR_FIELDS + _RAGGED_FIELDS, "object")}

_FLOAT32_MAX: Final = float(np.finfo(np.float32).max)


def _integer_schema(name: str) -> dict[str, Any]:
    _, low, high = _INT_FIELDS[name]
    return {"type": "integer", "minimum": low, "maximum": high}


def _float_list_schema(description: str, length: int | None = None) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "array", "items": {"type": "number"}, "description": description}
    if length is not None:
        schema.update(minItems=length, maxItems=length)
    return schema


STEP_JSON_SCHEMA: Final[dict[str, Any]] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": STEP_SCHEMA_NAME,
    "description": "One transition of a safelane rollout (physical units: m, m/s).",
    "type": "object",
    "properties": {
        "episode_id": {**_integer_schema("episode_id"), "description": "Episode identifier."},
        "step": {**_integer_schema("step"), "description": "Step index within the episode."},
        "state": _float_list_schema("Physical state: ego_y, ego_v, then (dx, dv, dy) for FL, FC, FR, "
                                  "RL, RC, RR.", STATE_LEN),
        "policy_action": {**_integer_schema("policy_action"), "description": "Action the policy chose."},
        "action": {**_integer_schema("action"), "description": "Action executed (after the shield)."},
        "reward": {"type": "number", "description": "Reward of the transition."},
        "next_state": _float_list_schema("Physical state after the step.", STATE_LEN),
        "terminated": {"type": "boolean"},
        "truncated": {"type": "boolean"},
        "collision": {"type": "boolean"},
        "override": {"type": "boolean", "description": "The shield replaced the policy action."},
        "rule_violation": {"type": "boolean"},
        "n_traffic": {**_integer_schema("n_traffic"), "description": "Number of traffic vehicles."},
        "seed": {**_integer_schema("seed"), "description": "Seed of the episode."},
        "ego_y": {"type": "number", "description": "Ego lateral position [m]."},
        "ego_v": {"type": "number", "description": "Ego speed [m/s]."},
        "traffic_dx": _float_list_schema("Traffic positions along the road relative to the ego [m] "
                                         "(n_traffic entries)."),
        "traffic_y": _float_list_schema("Traffic lateral positions [m] (n_traffic entries)."),
        "traffic_v": _float_list_schema("Traffic speeds [m/s] (n_traffic entries)."),
        "cost": {"type": "number", "description": "The simulator's per-step cost."},
        "collision_cause": {"enum": list(CAUSE_NAMES), "description": "Class of the step's collision."},
        "ego_responsible": {"type": ["boolean", "null"],
                            "description": "The ego is responsible for the collision by RSS "
                                           "(null: unknown)."},
        "collision_vehicle": {**_integer_schema("collision_vehicle"),
                              "description": "Index of the traffic vehicle hit (-1: none or unknown)."},
    },
    "required": [name for name in COLUMNS if name not in ADDED_IN_2_2],
    "additionalProperties": False,
}
"""JSON Schema (draft 2020-12) of a step message; every column of a row is a required property but
those of schema 2.2 (files written before them are read as :data:`~safelane.datasets.schema.ADDED_IN_2_2`
says)."""


class McapFormatError(SafelaneError):
    """An MCAP file (or a frame to export) does not hold a valid safelane rollout."""


class _FieldError(Exception):
    """A bad field of one step record (internal; wrapped into :class:`McapFormatError`)."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"field {field!r} {problem}")


# --------------------------------------------------------------------------------------------------
# Step records: validation shared by export (before writing) and import (after parsing)
# --------------------------------------------------------------------------------------------------


def _is_number(value: Any) -> bool:
    """Whether ``value`` is a finite JSON number that fits a float32 (``bool`` is not a number)."""
    # ``abs(x) <= max`` is False for NaN and infinities, and safe for integers of any size.
    return isinstance(value, (int, float)) and not isinstance(value, bool) and abs(value) <= _FLOAT32_MAX


def _check_float_list(record: dict[str, Any], name: str, length: int, what: str) -> None:
    value = record[name]
    if not (isinstance(value, list) and len(value) == length and all(map(_is_number, value))):
        raise _FieldError(name, f"must be a list of {length} numbers{what}")


def _check_record(record: dict[str, Any]) -> None:
    """Raise :class:`_FieldError` unless ``record`` is a well-typed step record.

    Args:
        record: a parsed JSON object (or a record built by the exporter).
    """
    for old, new in RENAMED_IN_2.items():  # written by a safelane of schema 1.x
        if old in record and new not in record:
            record[new] = record.pop(old)
    _fill_added_in_2_2(record)
    for name in COLUMNS:
        if name not in record:
            raise _FieldError(name, "is missing")
    for name, (_, low, high) in _INT_FIELDS.items():
        value = record[name]
        if not (isinstance(value, int) and not isinstance(value, bool) and low <= value <= high):
            raise _FieldError(name, f"must be an integer in {low}..{high}")
    for name in _BOOL_FIELDS:
        if not isinstance(record[name], bool):
            raise _FieldError(name, "must be a boolean")
    for name in _FLOAT_FIELDS:
        if not _is_number(record[name]):
            raise _FieldError(name, "must be a finite number")
    if record["collision_cause"] not in CAUSE_NAMES:
        raise _FieldError("collision_cause", f"must be one of {', '.join(CAUSE_NAMES)}")
    if record["ego_responsible"] is not None and not isinstance(record["ego_responsible"], bool):
        raise _FieldError("ego_responsible", "must be a boolean or null")
    for name in _VECTOR_FIELDS:
        _check_float_list(record, name, STATE_LEN, "")
    for name in _RAGGED_FIELDS:
        _check_float_list(record, name, record["n_traffic"], " (n_traffic)")
    extra = sorted(set(record) - set(COLUMNS))
    if extra:
        raise _FieldError(extra[0], "is not a field of a step message")


def collision_label(cause: str, responsible: bool | None) -> str:
    """The scene's text for a collision, e.g. ``cut_in: not the ego's fault`` (RSS)."""
    verdict = {True: "the ego's fault", False: "not the ego's fault", None: "responsibility unknown"}
    return f"{cause}: {verdict[responsible]} (RSS)"


def _fill_added_in_2_2(record: dict[str, Any]) -> None:
    """Give a record of a file written before schema 2.2 its columns, filled as the data allows."""
    if any(name in record for name in ADDED_IN_2_2):
        return
    violation, collision = record.get("rule_violation"), record.get("collision")
    if isinstance(violation, bool) and isinstance(collision, bool):
        record.update(cost=float(violation), collision_cause="unknown" if collision else "none",
                      ego_responsible=None, collision_vehicle=-1)


def _row_record(columns: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    """The JSON-ready step record of row ``i`` (Python ints, bools and float64-widened float32s)."""
    record: dict[str, Any] = {}
    for name, values in columns.items():
        value = values[i]
        try:
            if name in _INT_FIELDS:
                record[name] = int(value) if float(value).is_integer() else float(value)
            elif name in _BOOL_FIELDS:
                record[name] = bool(value) if isinstance(value, (bool, np.bool_)) else value
            elif name == "ego_responsible":
                record[name] = None if is_missing(value) else bool(value)
            elif name == "collision_cause":
                record[name] = str(value)
            elif name in _FLOAT_FIELDS:
                record[name] = float(np.float32(value))
            else:
                array = np.asarray(value, dtype=np.float32)
                record[name] = array.astype(np.float64).tolist() if array.ndim == 1 else None
        except (TypeError, ValueError, OverflowError):
            record[name] = None  # rejected by _check_record with the field's expected type
    return record


# --------------------------------------------------------------------------------------------------
# Scene: one foxglove.SceneUpdate per step
# --------------------------------------------------------------------------------------------------


def _cube(pb: Any, x: float, y: float, length: float, width: float,
          color: tuple[float, float, float, float]) -> Any:
    """A vehicle box centred at ``(x, y)`` on the road surface."""
    height = VEHICLE_SIZE_M[2]
    return pb.CubePrimitive(
        pose=pb.Pose(position=pb.Vector3(x=x, y=y, z=height / 2), orientation=pb.Quaternion(w=1.0)),
        size=pb.Vector3(x=length, y=width, z=height),
        color=pb.Color(r=color[0], g=color[1], b=color[2], a=color[3]))


def _lane_lines(pb: Any, lines_y_m: np.ndarray) -> list[Any]:
    """One line per lane boundary."""
    return [pb.LinePrimitive(
        type=pb.LinePrimitive.LINE_STRIP, pose=pb.Pose(orientation=pb.Quaternion(w=1.0)),
        thickness=0.15, scale_invariant=False,
        points=[pb.Point3(x=-ROAD_HALF_LENGTH_M, y=float(y)), pb.Point3(x=ROAD_HALF_LENGTH_M, y=float(y))],
        color=pb.Color(r=0.9, g=0.9, b=0.9, a=1.0)) for y in lines_y_m]


def record_scene(record: dict[str, Any], lane_width_m: float, n_lanes: int) -> Scene:
    """The :class:`~safelane.core.scene.Scene` of a step record (what the env's renderer would draw)."""
    collision = bool(record["collision"])
    return build_scene(record["ego_y"], record["traffic_dx"], record["traffic_y"], lane_width_m=lane_width_m,
                       n_lanes=n_lanes, collision=collision,
                       collision_vehicle=int(record["collision_vehicle"]),
                       label=collision_label(record["collision_cause"], record["ego_responsible"])
                       if collision else "", state=np.asarray(record["state"]))


def _label_primitive(pb: Any, label: str, ego_y_m: float) -> Any:
    """The text above the ego (a collision's cause and responsibility)."""
    return pb.TextPrimitive(
        pose=pb.Pose(position=pb.Vector3(x=0.0, y=ego_y_m, z=3.0), orientation=pb.Quaternion(w=1.0)),
        billboard=True, font_size=14.0, scale_invariant=True, color=pb.Color(r=1.0, g=1.0, b=1.0, a=1.0),
        text=label)


def _label_text(pb: Any, cause: str, responsible: bool | None, ego_y_m: float) -> bytes:
    """The serialized label of a collision (for the batched path)."""
    return _label_primitive(pb, collision_label(cause, responsible), ego_y_m).SerializeToString()


def _timestamp(pb: Any, log_time: int) -> Any:
    return pb.Timestamp(seconds=log_time // STEP_NS, nanos=log_time % STEP_NS)


def _scene_update(pb: Any, scene: Scene, record: dict[str, Any], log_time: int, lanes: list[Any],
                  entity_id: str = "road") -> Any:
    """The ``foxglove.SceneUpdate`` of one step: one entity with the lanes and the boxes of ``scene``."""
    cubes = [_cube(pb, *map(float, box), color) for box, color in zip(scene.boxes_m, scene.colors(),
                                                                          strict=True)]
    info = {k: record[k] for k in ("episode_id", "step", "policy_action", "action", "reward", "override",
                                   "collision_cause", "ego_responsible")}
    texts = [_label_primitive(pb, scene.label, float(scene.boxes_m[0, 1]))] if scene.label else []
    entity = pb.SceneEntity(
        timestamp=_timestamp(pb, log_time), frame_id=SCENE_FRAME_ID, id=entity_id, cubes=cubes, lines=lanes,
        texts=texts, metadata=[pb.KeyValuePair(key=k, value=str(v)) for k, v in info.items()])
    return pb.SceneUpdate(entities=[entity])


def _predicted_update(pb: Any, ghosts_m: np.ndarray, log_time: int) -> Any:
    """The predictor's futures of one step as translucent boxes in the ego frame."""
    length, width, _ = VEHICLE_SIZE_M
    color = ROLE_COLORS[GHOST]
    points = np.asarray(ghosts_m).reshape(-1, 2)
    cubes = [_cube(pb, float(x), float(y), length, width, color) for x, y in points]
    return pb.SceneUpdate(entities=[pb.SceneEntity(timestamp=_timestamp(pb, log_time),
                                                   frame_id=SCENE_FRAME_ID, id="predicted", cubes=cubes)])


def _frame_transform(pb: Any, x_m: float, log_time: int) -> Any:
    """``world`` -> ``ego``: the ego ``x_m`` along the road (its lateral position is in the scene)."""
    return pb.FrameTransform(timestamp=_timestamp(pb, log_time), parent_frame_id=WORLD_FRAME_ID,
                             child_frame_id=SCENE_FRAME_ID, translation=pb.Vector3(x=x_m, y=0.0, z=0.0),
                             rotation=pb.Quaternion(w=1.0))


def _protobuf_classes() -> Any:
    """A namespace with the foxglove protobuf classes used by the scene."""
    from types import SimpleNamespace

    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.Pose_pb2 import Pose
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from google.protobuf.timestamp_pb2 import Timestamp

    return SimpleNamespace(Color=Color, CubePrimitive=CubePrimitive, FrameTransform=FrameTransform,
                           KeyValuePair=KeyValuePair,
                           LinePrimitive=LinePrimitive, Point3=Point3, Pose=Pose, Quaternion=Quaternion,
                           SceneEntity=SceneEntity, SceneUpdate=SceneUpdate, TextPrimitive=TextPrimitive,
                           Timestamp=Timestamp, Vector3=Vector3)


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------


def _frame_columns(frame: pd.DataFrame) -> dict[str, np.ndarray]:
    """The columns of ``frame`` as numpy arrays, refusing a frame that lacks one."""
    legacy = not any(name in frame.columns for name in ADDED_IN_2_2)  # a frame of an older version:
    wanted = [name for name in COLUMNS if not (legacy and name in ADDED_IN_2_2)]  # each record is filled
    missing = [name for name in wanted if name not in frame.columns]
    if missing:
        raise McapFormatError(f"cannot export: the frame lacks column(s) {', '.join(missing)}")
    return {name: frame[name].to_numpy() for name in wanted}


def _compression() -> Any:
    """ZSTD chunk compression where ``zstandard`` is installed, else none."""
    import importlib.util

    from mcap.writer import CompressionType

    return CompressionType.ZSTD if importlib.util.find_spec("zstandard") else CompressionType.NONE


def _temporary_sibling(path: Path) -> tuple[Path, Any]:
    """A new hidden file next to ``path``, opened for binary writing (mode 0666 less the umask)."""
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue
        return tmp, os.fdopen(fd, "wb")


@dataclass(frozen=True)
class ExportSettings:
    """How :func:`export_mcap` draws and times the steps (besides the rows themselves)."""

    lane_width_m: float = 3.6
    """Lane width used to draw the lane boundaries [m]."""
    n_lanes: int = 3
    """Number of lanes drawn (lane 0 is centred at ``y = 0``)."""
    start_time_ns: int = 0
    """Log time of the first step [ns since the Unix epoch]."""
    step_ns: int = STEP_NS
    """Log-time spacing of consecutive steps (the simulator's step) [ns]."""
    provenance: dict[str, Any] | None = None
    """The source version's provenance, stored in the metadata record as JSON."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lane_width_m) and self.lane_width_m > 0):
            raise ConfigError(f"lane_width_m must be a positive number, got {self.lane_width_m}")
        if int(self.n_lanes) != self.n_lanes or self.n_lanes < 1:
            raise ConfigError(f"n_lanes must be a positive integer, got {self.n_lanes}")
        if not 0 <= self.start_time_ns < 2**63 - 2**53:
            raise ConfigError(f"start_time_ns must be in [0, 2^63 - 2^53), got {self.start_time_ns}")
        if not 0 < self.step_ns <= 3600 * STEP_NS:
            raise ConfigError(f"step_ns must be in (0, 1 h], got {self.step_ns}")


def _metadata(dataset_id: str, n: int, settings: ExportSettings) -> dict[str, str]:
    meta = {"dataset_id": dataset_id, "format": FORMAT, "steps": str(n),
            "start_time_ns": str(settings.start_time_ns), "step_ns": str(settings.step_ns)}
    if settings.provenance is not None:
        meta["provenance"] = json.dumps(settings.provenance, sort_keys=True, default=str)
    return meta


@dataclass
class _Track:
    """Where the ego is along the road in its episode (the ``world`` -> ``ego`` transform)."""

    x_m: float = 0.0
    episode: Any = None

    def advance(self, episode: Any, ego_v_mps: float, step_ns: int) -> float:
        """The ego's position at this row (0 at an episode's first row); then move it on by one step."""
        if episode != self.episode:
            self.x_m, self.episode = 0.0, episode
        x_m = self.x_m
        self.x_m += ego_v_mps * step_ns / STEP_NS
        return x_m


def _write_row(writer: Any, channels: tuple, pb: Any, lanes: list[Any], columns: dict[str, np.ndarray],
               i: int, settings: ExportSettings, track: _Track, predicted: list[np.ndarray] | None) -> None:
    """Check and write row ``i`` message by message (the reference path; it names a bad row)."""
    step_channel, scene_channel, tf_channel, predicted_channel = channels
    with np.errstate(over="ignore", invalid="ignore"):  # overflow to inf is reported below
        record = _row_record(columns, i)
    try:
        _check_record(record)
    except _FieldError as err:
        raise McapFormatError(f"cannot export row {i}: {err}") from None
    x_m = track.advance(record["episode_id"], record["ego_v"], settings.step_ns)
    t = settings.start_time_ns + i * settings.step_ns
    writer.add_message(step_channel, log_time=t, publish_time=t, sequence=i,
                       data=json.dumps(record, allow_nan=False, separators=(",", ":")).encode())
    scene = record_scene(record, settings.lane_width_m, settings.n_lanes)
    writer.add_message(scene_channel, log_time=t, publish_time=t, sequence=i,
                       data=_scene_update(pb, scene, record, t, lanes).SerializeToString())
    writer.add_message(tf_channel, log_time=t, publish_time=t, sequence=i,
                       data=_frame_transform(pb, x_m, t).SerializeToString())
    if predicted_channel is not None:
        writer.add_message(predicted_channel, log_time=t, publish_time=t, sequence=i,
                           data=_predicted_update(pb, predicted[i], t).SerializeToString())


def _write_batch(writer: Any, channels: tuple, pb: Any, templates: SceneTemplates, batch: Rows, lo: int,
                 settings: ExportSettings, track: _Track, predicted: list[np.ndarray] | None) -> None:
    """Write the checked rows ``lo ..`` of ``batch``, each channel's messages encoded together."""
    step_channel, scene_channel, tf_channel, predicted_channel = channels
    count = len(batch.ego_y)
    times = [settings.start_time_ns + i * settings.step_ns for i in range(lo, lo + count)]
    x_m = [track.advance(e, v, settings.step_ns)
           for e, v in zip(batch.lists["episode_id"], batch.lists["ego_v"], strict=True)]
    messages = [step_messages(batch), scene_messages(batch, templates, times, partial(_label_text, pb)),
                transform_messages(templates, x_m, times)]
    for j, t in enumerate(times):
        i = lo + j
        writer.add_message(step_channel, log_time=t, publish_time=t, sequence=i, data=messages[0][j])
        writer.add_message(scene_channel, log_time=t, publish_time=t, sequence=i, data=messages[1][j])
        writer.add_message(tf_channel, log_time=t, publish_time=t, sequence=i, data=messages[2][j])
        if predicted_channel is not None:
            writer.add_message(predicted_channel, log_time=t, publish_time=t, sequence=i,
                               data=_predicted_update(pb, predicted[i], t).SerializeToString())


def _write_steps(stream: Any, columns: dict[str, np.ndarray], n: int, dataset_id: str,
                 settings: ExportSettings, predicted: list[np.ndarray] | None) -> None:
    """Write the MCAP content (the channels and the metadata record) to an open binary stream."""
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema

    pb = _protobuf_classes()
    writer = Writer(stream, compression=_compression())
    writer.start(profile="", library="safelane")
    step_schema = writer.register_schema(name=STEP_SCHEMA_NAME, encoding="jsonschema",
                                         data=json.dumps(STEP_JSON_SCHEMA).encode())
    step_channel = writer.register_channel(topic=STEP_TOPIC, message_encoding="json",
                                           schema_id=step_schema)
    scene_schema = register_schema(writer, pb.SceneUpdate)
    scene_channel = writer.register_channel(topic=SCENE_TOPIC, message_encoding="protobuf",
                                            schema_id=scene_schema)
    tf_channel = writer.register_channel(topic=TF_TOPIC, message_encoding="protobuf",
                                         schema_id=register_schema(writer, pb.FrameTransform))
    predicted_channel = None if predicted is None else writer.register_channel(
        topic=PREDICTED_TOPIC, message_encoding="protobuf", schema_id=scene_schema)
    channels = (step_channel, scene_channel, tf_channel, predicted_channel)
    lanes = _lane_lines(pb, lane_lines(settings.lane_width_m, settings.n_lanes))
    length, width, _ = VEHICLE_SIZE_M
    role_cubes = [_cube(pb, *CENTRE_MARKS, length, width, ROLE_COLORS[role]).SerializeToString()
                  for role in range(len(ROLES))]
    templates = SceneTemplates.build(role_cubes, [line.SerializeToString() for line in lanes], SCENE_FRAME_ID,
                                     WORLD_FRAME_ID)
    track = _Track()
    for lo in range(0, n, BATCH_ROWS):
        part = {name: values[lo:lo + BATCH_ROWS] for name, values in columns.items()}
        batch = rows(part)
        if batch is None:  # a value the batch path cannot vouch for: the per-row checks name it
            for i in range(lo, min(n, lo + BATCH_ROWS)):
                _write_row(writer, channels, pb, lanes, columns, i, settings, track, predicted)
            continue
        _write_batch(writer, channels, pb, templates, batch, lo, settings, track, predicted)
    writer.add_metadata(METADATA_NAME, _metadata(dataset_id, n, settings))
    writer.finish()


def export_mcap(frame: pd.DataFrame, path: str | Path, dataset_id: str,
                settings: ExportSettings | None = None, predicted: list[np.ndarray] | None = None) -> int:
    """Write a rollout frame to an MCAP file that Foxglove can play.

    The file is written to a temporary sibling and renamed onto ``path`` at the end, so an interrupted
    export never leaves a partial file at ``path`` (an existing file there is replaced).

    Args:
        frame: transitions, one row per step, in play order (sorted by episode then step), with the
            columns of :data:`COLUMNS`.
        path: the MCAP file to write.
        dataset_id: identifier of the dataset, stored in the ``safelane`` metadata record.
        settings: lanes, timing and provenance (:class:`ExportSettings` () by default).
        predicted: per row, the predictor's future positions ``(P, 2)`` in the ego frame, written to
            :data:`PREDICTED_TOPIC` (None: no such channel).

    Returns:
        The number of steps written.

    Raises:
        McapFormatError: the frame lacks a column or a row holds a value the format cannot carry
            (wrong length, action outside 0..7, NaN or infinity, ...).
    """
    settings = settings or ExportSettings()
    columns = _frame_columns(frame)
    n = len(frame)
    if predicted is not None and len(predicted) != n:
        raise ConfigError(f"predicted has {len(predicted)} entries for {n} rows")
    path = Path(path)
    tmp, stream = _temporary_sibling(path)
    try:
        with stream:
            _write_steps(stream, columns, n, str(dataset_id), settings, predicted)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return n


def foxglove_layout() -> dict[str, Any]:
    """A Foxglove layout for an exported file: the 3D scene, speed and gap plots, and the step table.

    Import it in Foxglove with *Layouts -> Import from file*. The 3D panel follows the ``ego`` frame
    and shows :data:`SCENE_TOPIC`, :data:`PREDICTED_TOPIC` and the transforms; the plots show the ego's
    speed and the gaps (``dx``) to the vehicles ahead in the three lanes; the raw-messages panel shows
    the current step record.
    """
    from safelane.core.definitions import slot_index

    def series(path: str, label: str) -> dict[str, Any]:
        return {"value": f"{STEP_TOPIC}.{path}", "enabled": True, "timestampMethod": "receiveTime",
                "label": label}

    gaps = [series(f"state[{slot_index(slot, 'dx')}]", f"{slot} dx [m]") for slot in ("FL", "FC", "FR")]
    return {
        "configById": {
            "3D!scene": {"followTf": SCENE_FRAME_ID, "followMode": "follow-position",
                         "scene": {"enableStats": False},
                         "cameraState": {"distance": 60, "perspective": True, "phi": 50, "thetaOffset": 90,
                                         "targetOffset": [20, 3.6, 0]},
                         "topics": {SCENE_TOPIC: {"visible": True}, PREDICTED_TOPIC: {"visible": True}},
                         "transforms": {f"frame:{SCENE_FRAME_ID}": {"visible": True}}},
            "Plot!speed": {"title": "ego speed [m/s]", "paths": [series("ego_v", "ego_v [m/s]")],
                           "showLegend": True, "isSynced": True},
            "Plot!gaps": {"title": "gaps ahead [m]", "paths": gaps, "showLegend": True, "isSynced": True},
            "RawMessages!step": {"topicPath": STEP_TOPIC, "diffEnabled": False, "expansion": "all"},
        },
        "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 4.0},
        "layout": {"direction": "row", "splitPercentage": 60, "first": "3D!scene",
                   "second": {"direction": "column", "first": {"direction": "column", "first": "Plot!speed",
                                                                "second": "Plot!gaps"},
                              "second": "RawMessages!step", "splitPercentage": 60}},
    }


# --------------------------------------------------------------------------------------------------
# Import
# --------------------------------------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    """A library exception as one short line."""
    from mcap.exceptions import EndOfFile, InvalidMagic, RecordLengthLimitExceeded

    if isinstance(exc, InvalidMagic):
        return "not an MCAP file (bad magic bytes)"
    if isinstance(exc, RecordLengthLimitExceeded):  # the limit is the file's size
        return f"corrupt MCAP file ({str(exc).replace('exceeds limit', 'is longer than the file,')} bytes)"
    if isinstance(exc, (EndOfFile, struct.error)):  # struct.error: a short read of a fixed-size field
        return "the file ends early (truncated MCAP file)"
    text = " ".join(str(exc).split())[:200]
    return f"corrupt MCAP file ({type(exc).__name__}{': ' + text if text else ''})"


MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The bytes every MCAP file starts and ends with (MCAP specification, version 0)."""
MAX_CHUNK_BYTES = 64 << 20
"""Largest uncompressed chunk read (the exporter's are about 1 MiB): a chunk that claims more, or that
decompresses to more, is refused before the memory is allocated."""
MAX_EXPANSION = 64
"""Most bytes all chunks together may decompress to, per byte of the file (the exporter's zstd files
expand about 9x), plus one chunk: a small file cannot make the reader hold gigabytes."""
CHUNK_COMPRESSIONS = ("", "zstd", "lz4")
"""Chunk compressions read (the MCAP specification's)."""


def _bounded_records(path: Path, stream: Any) -> Any:
    """The file's records in order, chunks decompressed within :data:`MAX_CHUNK_BYTES` and the budget."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    size = path.stat().st_size
    budget = MAX_EXPANSION * size + MAX_CHUNK_BYTES
    reader = StreamReader(stream, validate_crcs=True, emit_chunks=True, record_size_limit=max(size, 1))
    for number, record in enumerate(reader.records):
        if not isinstance(record, Chunk):
            yield record
            continue
        raw = _decompress(path, number, record, min(MAX_CHUNK_BYTES, budget))
        budget -= len(raw)
        yield from breakup_chunk(dataclasses.replace(record, compression="", data=raw), validate_crc=True)


def _decompress(path: Path, number: int, chunk: Any, limit: int) -> bytes:
    """A chunk's bytes, refused past ``limit`` or unless they are exactly the size its header claims."""
    where = f"{path}: chunk record {number}"
    if chunk.compression not in CHUNK_COMPRESSIONS:
        raise McapFormatError(f"{where} uses compression {chunk.compression!r}, which this reader does not "
                              f"read ({', '.join(c or 'none' for c in CHUNK_COMPRESSIONS)})")
    if chunk.uncompressed_size > limit:
        raise McapFormatError(f"{where} claims {chunk.uncompressed_size:,} bytes uncompressed, more than the "
                              f"{limit:,} this reader accepts (MAX_CHUNK_BYTES, MAX_EXPANSION x the file)")
    try:
        if chunk.compression == "zstd":
            import zstandard

            reader = zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True)
            raw = bytearray()
            while len(raw) <= limit:
                piece = reader.read(1 << 20)
                if not piece:
                    break
                raw += piece
        elif chunk.compression == "lz4":
            import lz4.frame

            raw = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=limit + 1)
        else:
            raw = chunk.data
    except Exception as exc:  # noqa: BLE001 - any decoder failure means a corrupt chunk
        raise McapFormatError(f"{where} does not decompress ({_one_line(exc)})") from None
    if len(raw) != chunk.uncompressed_size:
        more = "more than" if len(raw) > chunk.uncompressed_size else ""
        raise McapFormatError(f"{where} decompresses to {more} {len(raw):,} bytes, not the "
                              f"{chunk.uncompressed_size:,} its header claims".replace("  ", " "))
    return bytes(raw)


def _read_file(path: Path) -> tuple[dict[int, Any], list[tuple[int, bytes]], dict[str, str] | None]:
    """Read every record of an MCAP file, in file order, validating its structure and CRCs.

    Returns:
        The step channels by id (with their schema, or ``None``), the step messages as
        ``(channel_id, data)`` in file order, and the ``safelane`` metadata (``None`` if absent).
    """
    from mcap.records import Channel, Message, Metadata, Schema

    schemas: dict[int, Any] = {}
    channels: dict[int, tuple[Any, Any]] = {}
    step_channels: dict[int, tuple[Any, Any]] = {}
    messages: list[tuple[int, bytes]] = []
    metadata: dict[str, str] | None = None
    try:
        with open(path, "rb") as stream:
            for record in _bounded_records(path, stream):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = (record, schemas.get(record.schema_id))
                    if record.topic == STEP_TOPIC:
                        step_channels[record.id] = channels[record.id]
                elif isinstance(record, Message):
                    if record.channel_id not in channels:
                        raise McapFormatError(f"{path}: a message refers to channel {record.channel_id}, "
                                              "which the file never defines")
                    if record.channel_id in step_channels:
                        messages.append((record.channel_id, record.data))
                elif isinstance(record, Metadata) and record.name == METADATA_NAME and metadata is None:
                    metadata = dict(record.metadata)
    except McapFormatError:
        raise
    except OSError as exc:
        raise McapFormatError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 - any library failure means a corrupt file
        empty = path.is_file() and path.stat().st_size == 0
        raise McapFormatError(f"{path}: {'the file is empty' if empty else _one_line(exc)}") from None
    with open(path, "rb") as stream:
        stream.seek(max(path.stat().st_size - len(MCAP_MAGIC), 0))
        if stream.read() != MCAP_MAGIC:
            raise McapFormatError(f"{path}: data after the MCAP end magic (appended to or corrupt)")
    return step_channels, messages, metadata


def _check_step_channels(path: Path, step_channels: dict[int, Any]) -> None:
    """Refuse a file without a step channel or with a step channel of another schema or encoding."""
    if not step_channels:
        raise McapFormatError(f"{path}: no {STEP_TOPIC} channel (not a safelane rollout MCAP file)")
    for channel, schema in step_channels.values():
        name = schema.name if schema is not None else "<none>"
        encoding = schema.encoding if schema is not None else ""
        if name != STEP_SCHEMA_NAME or encoding != "jsonschema" or channel.message_encoding != "json":
            raise McapFormatError(
                f"unknown schema {name!r} (schema encoding {encoding!r}, message encoding "
                f"{channel.message_encoding!r}) on {STEP_TOPIC}: expected {STEP_SCHEMA_NAME!r} "
                "(jsonschema/json)")


def _check_metadata(path: Path, metadata: dict[str, str], n: int) -> None:
    """Refuse a ``safelane`` record of another format, or one whose step count disagrees."""
    fmt = metadata.get("format", FORMAT)
    if fmt.split("/")[0] != FORMAT.split("/")[0] or fmt.split("/")[-1].split(".")[0] != "1":
        raise McapFormatError(f"{path}: unsupported format {fmt!r} (this reader reads {FORMAT})")
    steps = metadata.get("steps")
    if steps is not None and steps != str(n):
        raise McapFormatError(f"{path}: the metadata says {steps} steps but the file holds {n} "
                              f"messages on {STEP_TOPIC}")


def _reject_constant(name: str) -> float:
    raise ValueError(f"non-standard JSON constant {name}")


def _parse_step(index: int, data: bytes) -> dict[str, Any]:
    """Parse and validate step message ``index``."""
    where = f"message {index} on {STEP_TOPIC}"
    try:
        record = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise McapFormatError(f"{where}: not valid JSON ({' '.join(str(exc).split())[:120]})") from None
    if not isinstance(record, dict):
        raise McapFormatError(f"{where}: must be a JSON object, got {type(record).__name__}")
    try:
        _check_record(record)
    except _FieldError as err:
        raise McapFormatError(f"{where}: {err}") from None
    return record


def _records_frame(records: list[dict[str, Any]]) -> pd.DataFrame:
    """The frame of validated step records, with the dtypes of :data:`COLUMNS`."""
    import pandas as pd

    data: dict[str, np.ndarray] = {}
    for name in COLUMNS:
        if name in ("collision_cause", "ego_responsible"):
            column = np.asarray([record[name] for record in records], dtype=object)
        elif _DTYPES[name] == "object":
            column = np.empty(len(records), dtype=object)
            for i, record in enumerate(records):
                column[i] = np.asarray(record[name], dtype=np.float64).astype(np.float32)
        else:
            column = np.asarray([record[name] for record in records], dtype=_DTYPES[name])
        data[name] = column
    return pd.DataFrame({name: pd.Series(data[name], dtype=_DTYPES[name]) for name in COLUMNS})


def import_mcap(path: str | Path) -> tuple[pd.DataFrame, dict[str, str]]:
    """Read a rollout back from an MCAP file written by :func:`export_mcap`.

    Only the :data:`STEP_TOPIC` channel is read (the scene channel is ignored); every step message is
    validated. Rows come back in file order.

    Args:
        path: the MCAP file.

    Returns:
        ``(frame, metadata)``: the transitions with the columns and dtypes of :data:`COLUMNS`
        (``state``, ``next_state`` and ``traffic_*`` as float32 arrays) and the ``safelane`` metadata
        record (``{}`` if the file has none).

    Raises:
        McapFormatError: the file is missing, not MCAP, truncated or corrupt, has no step channel,
            has a step channel of another schema, or holds a bad step message (the one-line message
            names the message index, the topic and the field).
    """
    path = Path(path)
    step_channels, messages, metadata = _read_file(path)
    _check_step_channels(path, step_channels)
    if metadata is not None:
        _check_metadata(path, metadata, len(messages))
    records = [_parse_step(i, data) for i, (_, data) in enumerate(messages)]
    return _records_frame(records), metadata or {}


__all__ = ["COLUMNS", "FORMAT", "PREDICTED_TOPIC", "SCENE_TOPIC", "STEP_JSON_SCHEMA", "STEP_SCHEMA_NAME",
           "STEP_TOPIC", "TF_TOPIC", "ExportSettings", "McapFormatError", "export_mcap", "foxglove_layout",
           "import_mcap"]
