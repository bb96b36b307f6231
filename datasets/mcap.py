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

import json
import math
import os
import secrets
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from safelane.core.errors import ConfigError
from safelane.core.scene import ROLE_COLORS, ROLES, VEHICLE_SIZE_M, lane_lines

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
from .mcap_read import import_mcap
from .mcap_scene import (
    _cube,
    _frame_transform,
    _label_text,
    _lane_lines,
    _predicted_update,
    _protobuf_classes,
    _scene_update,
    record_scene,
)
from .mcap_schema import (
    COLUMNS,
    FORMAT,
    METADATA_NAME,
    PREDICTED_TOPIC,
    SCENE_FRAME_ID,
    SCENE_TOPIC,
    STEP_JSON_SCHEMA,
    STEP_NS,
    STEP_SCHEMA_NAME,
    STEP_TOPIC,
    TF_TOPIC,
    WORLD_FRAME_ID,
    McapFormatError,
    _check_record,
    _FieldError,
    _row_record,
)
from .schema import ADDED_IN_2_2

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pandas as pd

__all__ = ["COLUMNS", "FORMAT", "PREDICTED_TOPIC", "SCENE_TOPIC", "STEP_JSON_SCHEMA", "STEP_SCHEMA_NAME",
           "STEP_TOPIC", "TF_TOPIC", "ExportSettings", "McapFormatError", "export_mcap", "foxglove_layout",
           "import_mcap"]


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
