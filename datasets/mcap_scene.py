"""The scene channels of an MCAP export: a ``foxglove.SceneUpdate`` and a ``FrameTransform`` per step."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from safelane.core.scene import GHOST, ROLE_COLORS, VEHICLE_SIZE_M, Scene, build_scene

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass
from .mcap_schema import ROAD_HALF_LENGTH_M, SCENE_FRAME_ID, STEP_NS, WORLD_FRAME_ID, collision_label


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
