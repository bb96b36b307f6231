"""The static rule, time to collision and the TTC-chosen safe action on hand-worked cases."""

import numpy as np
import pytest

from safelane.core.definitions import Action, slot_index
from safelane.rl.highway.config import HighwayConfig, SafetyRuleConfig
from safelane.rl.highway.safety_rule import (
    action_margin,
    front_margin,
    front_ttc,
    predict_constant_speed,
    rear_margin,
    safe_action_by_ttc,
    static_margin,
    static_violation,
    time_to_collision,
)
from safelane.rl.highway.sim import HighwaySim, Scene

CFG = HighwayConfig()


def state_with(**slots):
    """A physical state with the ego at lane 1, 27 m/s, and the given (dx, dv) per slot."""
    sim = HighwaySim(1, CFG, autoreset=False)
    _, state = sim.load_scene(0, Scene(3.6, 27.0))
    for name, (dx, dv) in slots.items():
        state[slot_index(name, "dx")] = dx
        state[slot_index(name, "dv")] = dv
    return state


def test_margins_worked_numbers():
    assert front_margin(30.0, -2.0, 3.0, 15.0) == pytest.approx(9.0)    # 30 - 3*2 - 15
    assert front_margin(20.0, -2.0, 3.0, 15.0) == pytest.approx(-1.0)
    assert rear_margin(-20.0, 3.0, 1.5, 15.0) == pytest.approx(0.5)     # 20 - 1.5*3 - 15
    assert rear_margin(-20.0, 4.0, 1.5, 15.0) == pytest.approx(-1.0)


def test_empty_slot_is_safe():
    state = state_with()
    assert static_margin(state, CFG) == np.inf
    assert not static_violation(state, CFG)


def test_front_rule_on_state():
    assert static_violation(state_with(FC=(20.0, -2.0)), CFG)
    assert not static_violation(state_with(FC=(22.0, -2.0)), CFG)
    assert static_margin(state_with(FC=(30.0, 1.0)), CFG) == pytest.approx(18.0)


def test_lane_change_into_closing_rear_vehicle_is_caught():
    # RL: 20 m behind in the left lane, 5 m/s faster: 20 - 1.5*5 - 15 = -2.5 < 0.
    state = state_with(RL=(-20.0, 5.0))
    outcome = predict_constant_speed(state[None], np.array([Action.MAINTAIN_LEFT]), CFG)
    assert action_margin(outcome, np.array([Action.MAINTAIN_LEFT]), CFG)[0] < 0
    keep = predict_constant_speed(state[None], np.array([Action.MAINTAIN]), CFG)
    assert action_margin(keep, np.array([Action.MAINTAIN]), CFG)[0] == np.inf
    right = predict_constant_speed(state[None], np.array([Action.MAINTAIN_RIGHT]), CFG)
    assert action_margin(right, np.array([Action.MAINTAIN_RIGHT]), CFG)[0] == np.inf


def test_predict_constant_speed_worked_numbers():
    state = state_with(FC=(40.0, -3.0))
    out = predict_constant_speed(state[None], np.array([Action.HARD_BRAKE]), CFG)[0]
    assert out[1] == pytest.approx(23.0)
    assert out[slot_index("FC", "dx")] == pytest.approx(37.0)       # 40 - 3 m
    assert out[slot_index("FC", "dv")] == pytest.approx(24.0 - 23.0)
    assert out[slot_index("RC", "dv")] == pytest.approx(22.0 - 23.0)  # sentinel follows ego speed


def test_time_to_collision():
    assert time_to_collision(np.array(38.0), np.array(-5.0), 8.0) == pytest.approx(6.0)
    assert time_to_collision(np.array(38.0), np.array(0.0), 8.0) == np.inf
    assert time_to_collision(np.array(38.0), np.array(2.0), 8.0) == np.inf
    assert time_to_collision(np.array(6.0), np.array(-1.0), 8.0) == 0.0
    assert front_ttc(state_with(), CFG) == np.inf
    assert front_ttc(state_with(FC=(28.0, -4.0)), CFG) == pytest.approx(5.0)


@pytest.mark.parametrize(("ttc", "action"), [
    (0.0, Action.HARD_BRAKE), (2.0, Action.HARD_BRAKE), (2.01, Action.BRAKE),
    (4.0, Action.BRAKE), (4.01, Action.MAINTAIN), (np.inf, Action.MAINTAIN),
])
def test_safe_action_thresholds(ttc, action):
    rule = SafetyRuleConfig(hard_brake_ttc_s=2.0, brake_ttc_s=4.0)
    assert safe_action_by_ttc(np.array([ttc]), rule)[0] == action


def test_env_flags_rule_violation():
    sim = HighwaySim(1, CFG, autoreset=False)
    sim.load_scene(0, Scene(3.6, 27.0, ((21.0, 3.6, 25.0),)))
    r = sim.step(np.array([Action.MAINTAIN]))
    # after the step: dx = 19, dv = -2 -> 19 - 6 - 15 < 0
    assert r.rule_violations[0]
    assert r.rule_violations[0] == static_violation(r.states[0], CFG)
