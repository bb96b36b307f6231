"""The MCAP export's topics, its step schema and the checks of a step record (:mod:`.mcap`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Final

import numpy as np

from safelane.core.errors import SafelaneError

from .schema import ADDED_IN_2_2, CAUSE_NAMES, COLUMN_ORDER, RENAMED_IN_2, is_missing

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass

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
