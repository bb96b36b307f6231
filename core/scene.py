"""The top-down scene of one highway step, shared by the env's renderer and the MCAP export.

A :class:`Scene` is what both drawings show, in the ego frame (``x`` along the road relative to the
ego, ``y`` lateral with lane ``i`` centred at ``y = i * lane_width_m``): the lane boundaries, one box
per vehicle with its :data:`ROLES` entry (the ego, traffic, the six vehicles the observation sees, the
vehicle hit in a collision, a predicted future), the static rule's required gap ahead of the ego, and
a label on a collision. :func:`build_scene` makes one from a step's raw kinematics; the renderer
(:mod:`safelane.rl.highway.render`) rasterizes it and :mod:`safelane.datasets.mcap` turns it into a
``foxglove.SceneUpdate``. Plain numpy: nothing here imports the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from .definitions import EGO_V, EGO_Y, SLOT_IS_FRONT, SLOTS, slot_index

VEHICLE_SIZE_M: Final = (4.5, 1.8, 1.5)
"""(length, width, height) of a drawn vehicle [m]."""

ROLES: Final = ("ego", "traffic", "observed", "hit", "ghost")
"""Box roles by code: the ego; a traffic vehicle; one of the six the observation holds (a slot);
the vehicle the ego collided with; a predicted future position (:func:`ghost_boxes`)."""

EGO, TRAFFIC, OBSERVED, HIT, GHOST = range(len(ROLES))

ROLE_COLORS: Final = {
    EGO: (0.1, 0.8, 0.2, 1.0), TRAFFIC: (0.2, 0.45, 1.0, 1.0), OBSERVED: (0.35, 0.7, 1.0, 1.0),
    HIT: (0.9, 0.1, 0.1, 1.0), GHOST: (1.0, 0.85, 0.2, 0.35),
}
"""RGBA in [0, 1] of each role (green ego, blue traffic, light blue observed, red hit, amber ghost)."""

COLLISION_COLOR: Final = ROLE_COLORS[HIT]
"""Colour of the ego and the vehicle hit on a step that ends in a collision (red)."""

ZONE_COLORS: Final = {False: (0.1, 0.8, 0.2, 0.2), True: (0.9, 0.1, 0.1, 0.35)}
"""RGBA of the rule's gap zone ahead of the ego: faint green while the gap holds, red when violated."""


@dataclass(frozen=True)
class Scene:
    """One step drawn from above, in the ego frame."""

    lane_lines_y_m: np.ndarray
    """Lateral positions of the lane boundaries, ``(n_lanes + 1,)`` [m]."""
    boxes_m: np.ndarray
    """One row per box: centre x, centre y, length, width, ``(M, 4)`` [m]; the ego is row 0."""
    roles: np.ndarray
    """Role code of each box (an index of :data:`ROLES`), ``(M,)``."""
    collision: bool
    """The step ends in a collision (the ego is drawn in :data:`COLLISION_COLOR`)."""
    label: str
    """Text shown above the ego ("" for none): the cause and responsibility of a collision."""
    zone_m: tuple[float, float] | None
    """The rule's required gap ahead of the ego as (start x, end x) [m]; None when not known."""
    zone_violated: bool
    """The front vehicle is inside the zone (the static rule fails)."""
    ghost_tracks: tuple[np.ndarray, ...] = ()
    """Predicted futures per vehicle (:func:`future_tracks`): rows ``(x, y, step)``, step 0 = now."""
    caption: str = ""
    """One line drawn in a frame's corner (``record``: step, speed, action, shield, predicted risk)."""

    def colors(self) -> list[tuple[float, float, float, float]]:
        """RGBA of every box, the ego in :data:`COLLISION_COLOR` on a collision."""
        colors = [ROLE_COLORS[int(r)] for r in self.roles]
        if self.collision:
            colors[0] = COLLISION_COLOR
        return colors


def lane_lines(lane_width_m: float, n_lanes: int) -> np.ndarray:
    """Lateral positions of the ``n_lanes + 1`` boundaries (lane ``i`` centred at ``i * lane_width_m``).

    >>> lane_lines(3.6, 3).tolist()
    [-1.8, 1.8, 5.4, 9.0]
    """
    return (np.arange(n_lanes + 1) - 0.5) * lane_width_m


def observed_vehicles(state: np.ndarray, dx_m: np.ndarray, y_m: np.ndarray, range_m: float) -> np.ndarray:
    """Indices into ``dx_m``/``y_m`` of the vehicles the six slots of ``state`` describe.

    A slot's vehicle is the traffic vehicle nearest to the slot's ``(dx, ego_y + dy)``; an empty slot
    (``|dx| >= range_m``) names none.
    """
    found = []
    for slot in SLOTS:
        dx = state[slot_index(slot, "dx")]
        if not np.isfinite(dx) or abs(dx) >= range_m or len(dx_m) == 0:
            continue
        y = state[EGO_Y] + state[slot_index(slot, "dy")]
        found.append(int(np.argmin(np.abs(dx_m - dx) + np.abs(y_m - y))))
    return np.unique(np.asarray(found, dtype=np.int64))


def rule_zone(state: np.ndarray, front_time_s: float, front_gap_m: float,
              range_m: float) -> tuple[tuple[float, float], bool]:
    """The gap the static rule requires ahead of the ego and whether the front vehicle is inside it.

    The rule holds while ``dx + T * dv - d_min > 0`` for the front vehicle in the ego's lane, so the
    zone reaches ``d_min - T * dv`` ahead of the ego (``d_min`` alone without a vehicle ahead): the rule
    fails exactly when the front vehicle's centre (the ``dx`` of the state) is inside the zone.
    """
    dx, dv = state[slot_index("FC", "dx")], state[slot_index("FC", "dv")]
    present = bool(np.isfinite(dx) and abs(dx) < range_m and SLOT_IS_FRONT[SLOTS.index("FC")])
    need = max(0.0, front_gap_m - front_time_s * float(dv)) if present else front_gap_m
    violated = present and float(dx) + front_time_s * float(dv) - front_gap_m <= 0.0
    return (0.0, need), violated


def build_scene(ego_y_m: float, traffic_dx_m, traffic_y_m, *, lane_width_m: float = 3.6, n_lanes: int = 3,
                collision: bool = False, collision_vehicle: int = -1, label: str = "",
                state: np.ndarray | None = None, rule: tuple[float, float] | None = None,
                range_m: float = 100.0, ghosts_m: np.ndarray | None = None,
                ghost_tracks: tuple[np.ndarray, ...] = (), caption: str = "") -> Scene:
    """The scene of one step.

    Args:
        ego_y_m: the ego's lateral position [m].
        traffic_dx_m: each traffic vehicle's position relative to the ego (NaN entries are skipped) [m].
        traffic_y_m: each traffic vehicle's lateral position [m].
        lane_width_m: lane width [m].
        n_lanes: number of lanes.
        collision: the step ends in a collision.
        collision_vehicle: index of the traffic vehicle hit (-1: none).
        label: text above the ego ("" for none).
        state: the step's physical state (20 values); marks the observed vehicles and, with ``rule``,
            the rule's zone.
        rule: (front time [s], front gap [m]) of the static rule, to draw its zone.
        range_m: sensing range: a slot at or beyond it is empty [m].
        ghosts_m: predicted positions ``(P, 2)`` (x, y in this ego frame) drawn as ghosts.
        ghost_tracks: predicted futures per vehicle (:func:`future_tracks`), drawn as fading trails.
        caption: a line of text for the frame's corner.

    Returns:
        The :class:`Scene`.
    """
    dx = np.asarray(traffic_dx_m, dtype=np.float64)
    y = np.asarray(traffic_y_m, dtype=np.float64)
    keep = np.flatnonzero(np.isfinite(dx) & np.isfinite(y))
    roles = np.full(len(keep), TRAFFIC, dtype=np.int8)
    if state is not None:
        observed = observed_vehicles(np.asarray(state, dtype=np.float64), dx[keep], y[keep], range_m)
        roles[observed] = OBSERVED
    if collision and collision_vehicle >= 0:
        roles[keep == collision_vehicle] = HIT
    ghosts = np.zeros((0, 2)) if ghosts_m is None else np.asarray(ghosts_m, dtype=np.float64).reshape(-1, 2)
    length, width, _ = VEHICLE_SIZE_M
    centres = np.concatenate([[[0.0, float(ego_y_m)]], np.stack([dx[keep], y[keep]], axis=1), ghosts])
    boxes = np.concatenate([centres, np.tile([length, width], (len(centres), 1))], axis=1)
    all_roles = np.concatenate([[EGO], roles, np.full(len(ghosts), GHOST)]).astype(np.int8)
    zone, violated = (None, False)
    if state is not None and rule is not None:
        zone, violated = rule_zone(np.asarray(state, dtype=np.float64), rule[0], rule[1], range_m)
    return Scene(lane_lines_y_m=lane_lines(lane_width_m, n_lanes), boxes_m=boxes, roles=all_roles,
                 collision=bool(collision), label=label, zone_m=zone, zone_violated=violated,
                 ghost_tracks=tuple(ghost_tracks), caption=caption)


def future_positions(predicted: np.ndarray, dt_s: float, range_m: float,
                     current: np.ndarray | None = None) -> np.ndarray:
    """Ego-frame positions ``(P, 2)`` of the ego and the observed vehicles in ``k`` predicted states.

    Predicted slot offsets are relative to the future ego, which is ``sum(v_ego) * dt`` ahead of the
    current one after each step. A slot is skipped where the prediction puts it at or beyond the
    sensing range, and altogether when it is empty in ``current`` (the state predicted from: a learned
    predictor need not reproduce the empty-slot sentinel exactly). These are a prediction's ghosts.

    Args:
        predicted: ``(k, 20)`` predicted physical states.
        dt_s: the step [s].
        range_m: sensing range: a slot at or beyond it is empty [m].
        current: the present state ``(20,)``, if known.
    """
    predicted = np.asarray(predicted, dtype=np.float64)
    advance = np.cumsum(predicted[:, EGO_V]) * dt_s
    return np.concatenate([np.stack([x + advance, y], axis=1)[seen]
                           for _, x, y, seen in _predicted_columns(predicted, range_m, current)])


def future_tracks(predicted: np.ndarray, range_m: float, current: np.ndarray) -> list[np.ndarray]:
    """Each vehicle's predicted future as a track relative to the ego: rows ``(x, y, step)``, step 0 now.

    Positions are in the ego frame of their own step (the ego's advance taken out), so a track shows how
    the gap to its vehicle will change and stays beside the vehicle: the ego's track moves only
    sideways (a lane change); an observed vehicle's starts at its position in ``current`` and continues
    through the predicted steps where it stays within range (the points of :func:`future_positions`).

    >>> state = np.zeros(20); state[EGO_V] = 10.0; state[[slot_index(s, "dx") for s in SLOTS]] = 200.0
    >>> state[slot_index("FC", "dx")] = 30.0
    >>> future = np.repeat(state[None], 2, axis=0); future[:, slot_index("FC", "dx")] = [28.0, 26.0]
    >>> [t[:, 0].tolist() for t in future_tracks(future, 100.0, state)]
    [[0.0, 0.0, 0.0], [30.0, 28.0, 26.0]]
    """
    predicted = np.asarray(predicted, dtype=np.float64)
    current = np.asarray(current, dtype=np.float64)
    steps = np.arange(1, len(predicted) + 1, dtype=np.float64)
    ego_y = float(current[EGO_Y])
    tracks = []
    for slot, x, y, seen in _predicted_columns(predicted, range_m, current):
        now = [0.0, ego_y, 0.0] if slot is None else \
            [float(current[slot_index(slot, "dx")]), ego_y + float(current[slot_index(slot, "dy")]), 0.0]
        tracks.append(np.vstack([now, np.stack([x, y, steps], axis=1)[seen]]))
    return tracks


def _predicted_columns(predicted: np.ndarray, range_m: float, current: np.ndarray | None):
    """Each vehicle's predicted path: the ego (slot None), then each slot present in ``current``.

    Yields ``(slot, x, y, seen)`` per vehicle: ``x`` relative to the ego of each step, ``y`` lateral,
    ``seen`` the steps within range (every step for the ego).
    """
    ego_y = predicted[:, EGO_Y]
    yield None, np.zeros(len(predicted)), ego_y, np.ones(len(predicted), dtype=bool)
    for slot in SLOTS:
        if current is not None and not abs(float(current[slot_index(slot, "dx")])) < range_m:
            continue
        dx = predicted[:, slot_index(slot, "dx")]
        yield slot, dx, ego_y + predicted[:, slot_index(slot, "dy")], np.abs(dx) < range_m
