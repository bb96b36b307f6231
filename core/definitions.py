"""Action and state definitions shared by every package (the simulator's public vocabulary).

The 8 actions combine four longitudinal choices with lane keeping, and lane changes only while
maintaining speed or braking (the paper's section II-B). The 20-dimensional state holds the ego's lateral
position and speed followed by ``(dx, dv, dy)`` for the nearest vehicle in each of six slots.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Final

import numpy as np


class Action(IntEnum):
    """The discrete action set; the value is the index the agent outputs."""

    MAINTAIN = 0
    ACCELERATE = 1
    BRAKE = 2
    HARD_BRAKE = 3
    MAINTAIN_LEFT = 4
    MAINTAIN_RIGHT = 5
    BRAKE_LEFT = 6
    BRAKE_RIGHT = 7


N_ACTIONS: Final = len(Action)
ACTION_NAMES: Final = tuple(a.name.lower() for a in Action)

LONGITUDINAL_KIND: Final = (0, 1, 2, 3, 0, 0, 2, 2)
"""Per action: 0 maintain, 1 accelerate, 2 brake, 3 hard brake."""

LATERAL_DIRECTION: Final = (0, 0, 0, 0, 1, -1, 1, -1)
"""Per action: +1 toward the left neighbour lane (larger y), -1 toward the right, 0 lane keep."""

SLOTS: Final = ("FL", "FC", "FR", "RL", "RC", "RR")
"""Front/rear x left/centre/right lane, relative to the ego's lane."""

SLOT_IS_FRONT: Final = (True, True, True, False, False, False)

FEATURE_NAMES: Final = ("ego_y", "ego_v") + tuple(
    f"{slot}_{q}" for slot in SLOTS for q in ("dx", "dv", "dy")
)
"""Names of the 20 affordance indicators, in state order (physical units: m, m/s)."""

STATE_DIM: Final = len(FEATURE_NAMES)

COLLISION_CAUSES: Final = ("none", "ego_rear_end", "ego_lane_change", "cut_in", "rear_ended")
"""Collision classes by code (0 = no collision): the ego hit the vehicle ahead in its lane, its own
lateral move hit a vehicle, a traffic vehicle's lateral move, a follower hit the ego
(:mod:`safelane.rl.highway.responsibility`)."""


def collision_cause_names(codes) -> np.ndarray:
    """The names of collision class codes, as an object array.

    >>> collision_cause_names([0, 3]).tolist()
    ['none', 'cut_in']
    """
    return np.asarray(COLLISION_CAUSES, dtype=object)[np.asarray(codes, dtype=np.int64)]
EGO_Y: Final = 0
EGO_V: Final = 1


def slot_index(slot: str, quantity: str) -> int:
    """Column of ``quantity`` (``dx``, ``dv`` or ``dy``) of ``slot`` in the state vector.

    >>> slot_index("FC", "dx")
    5
    """
    return 2 + 3 * SLOTS.index(slot) + ("dx", "dv", "dy").index(quantity)
