"""Who is responsible for a collision: the collision classes and the RSS safe distance.

The kernel (:mod:`safelane.rl.highway.kernel`) follows every traffic vehicle's relation to the ego
each step and classifies a collision when it happens (docs/simulator.md, "Collisions and
responsibility"):

- a **danger** with vehicle ``i`` begins on the first step its body overlaps the ego's laterally
  while the bumper-to-bumper gap is below the RSS safe longitudinal distance (:func:`rss_distance`,
  the rear vehicle's view); it ends when the gap is safe again or the lateral overlap ends;
- its **cause** is fixed when it begins: the ego's lateral move created the overlap
  (``ego_lane_change``), the vehicle's lateral move did (``cut_in``), or the overlap already existed
  and the gap closed, with the ego behind (``ego_rear_end``) or in front (``rear_ended``);
- the ego is **responsible** for a collision with ``i`` when the danger was its own (its lateral
  move, or it closed the gap to a vehicle ahead: it did not keep the safe distance), or when it was
  the rear vehicle and did not brake (a brake action of at least ``brake_min_mps2``: RSS's proper
  response) on any step of the danger after the one it began on. A cut-in that takes away the ego's
  safe distance is the cutter's, as long as the ego then brakes; so is a follower closing in. A
  danger that exists when the episode starts is nobody's until the ego fails to respond.

Both functions are pure Python on floats and compiled into the kernel.
"""

from __future__ import annotations

from safelane.core.definitions import COLLISION_CAUSES

__all__ = ["COLLISION_CAUSES", "rss_distance"]

CAUSE_NONE, CAUSE_EGO_REAR_END, CAUSE_EGO_LANE_CHANGE, CAUSE_CUT_IN, CAUSE_REAR_ENDED = range(5)


def rss_distance(v_rear: float, v_front: float, response_time_s: float, accel_max_mps2: float,
                 brake_min_mps2: float, brake_max_mps2: float, v_floor_mps: float) -> float:
    """RSS safe longitudinal distance (bumper to bumper) of a rear vehicle behind a front one [m].

    The rear may accelerate at ``accel_max_mps2`` for ``response_time_s``, then brakes at
    ``brake_min_mps2``; the front brakes at ``brake_max_mps2``; both stop slowing at the highway's
    speed floor ``v_floor_mps`` (the textbook formula is the case ``v_floor_mps = 0``). Speeds
    below the floor count as the floor.

    >>> round(rss_distance(30.0, 30.0, 1.0, 2.0, 2.0, 6.0, 22.0), 3)   # 8 + 1 + 25 - 64/12
    28.667
    >>> rss_distance(22.0, 30.0, 1.0, 2.0, 2.0, 6.0, 22.0)             # front much faster: 0
    0.0
    """
    rho = response_time_s
    excess_rear = max(v_rear - v_floor_mps, 0.0)
    after_response = excess_rear + accel_max_mps2 * rho
    rear = excess_rear * rho + 0.5 * accel_max_mps2 * rho * rho
    rear += after_response * after_response / (2.0 * brake_min_mps2)
    excess_front = max(v_front - v_floor_mps, 0.0)
    front = excess_front * excess_front / (2.0 * brake_max_mps2)
    return max(rear - front, 0.0)
