"""The shared scene: which boxes a step has, their roles, the rule's zone and predicted futures."""

import numpy as np

from safelane.core.definitions import STATE_DIM, slot_index
from safelane.core.scene import EGO, GHOST, HIT, OBSERVED, TRAFFIC, build_scene, future_positions, rule_zone

RANGE = 100.0


def empty_state(ego_y=0.0, ego_v=20.0):
    state = np.zeros(STATE_DIM)
    state[0], state[1] = ego_y, ego_v
    state[2::3] = RANGE  # every slot empty (dx at the sensing range)
    return state


def test_roles_of_ego_traffic_observed_and_hit():
    state = empty_state()
    state[slot_index("FC", "dx")] = 30.0            # the vehicle 30 m ahead in the ego lane is observed
    dx, y = [30.0, 80.0, np.nan, -20.0], [0.0, 0.0, 0.0, 3.6]
    scene = build_scene(0.0, dx, y, state=state, collision=True, collision_vehicle=3, range_m=RANGE)
    assert scene.roles.tolist() == [EGO, OBSERVED, TRAFFIC, HIT]        # the NaN (inactive) slot is skipped
    assert scene.boxes_m[:, :2].tolist() == [[0.0, 0.0], [30.0, 0.0], [80.0, 0.0], [-20.0, 3.6]]
    colors = scene.colors()
    assert colors[0] == colors[3] != colors[1]                          # the ego is red like the vehicle hit


def test_rule_zone_reaches_the_required_gap_and_turns_red_inside_it():
    state = empty_state()
    state[slot_index("FC", "dx")], state[slot_index("FC", "dv")] = 30.5, -5.0   # closing at 5 m/s
    zone, violated = rule_zone(state, 3.0, 15.0, RANGE)
    assert zone == (0.0, 15.0 + 3.0 * 5.0) and not violated                  # 30 m needed, 30.5 m held
    state[slot_index("FC", "dx")] = 30.0
    assert rule_zone(state, 3.0, 15.0, RANGE)[1]                             # margin 0 fails the rule
    assert rule_zone(empty_state(), 3.0, 15.0, RANGE) == ((0.0, 15.0), False)


def test_future_positions_follow_the_ego_s_advance():
    k = 3
    predicted = np.tile(empty_state(ego_y=3.6, ego_v=10.0), (k, 1))
    predicted[:, slot_index("FC", "dx")] = [20.0, 19.0, 18.0]
    points = future_positions(predicted, 1.0, RANGE)
    assert points.tolist() == [[10.0, 3.6], [20.0, 3.6], [30.0, 3.6], [30.0, 3.6], [39.0, 3.6], [48.0, 3.6]]
    scene = build_scene(3.6, [], [], ghosts_m=points)
    assert scene.roles.tolist() == [EGO] + [GHOST] * 6
