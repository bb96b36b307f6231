"""The handcrafted safety module's pre- and post-action verdicts on constructed states."""

import numpy as np
import pytest

from safelane.core.definitions import Action, slot_index
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.sim import HighwaySim, Scene

CFG = HighwayConfig()
MODULE = HandcraftedSafety(CFG, penalty=10.0)


def state(scene):
    sim = HighwaySim(1, CFG, autoreset=False)
    return sim.load_scene(0, scene)[1][None]


@pytest.mark.parametrize(("dx", "closing", "replacement"), [
    (18.0, 5.0, Action.HARD_BRAKE),   # TTC = (18 - 8) / 5 = 2.0 s <= T_hb
    (18.5, 5.0, Action.BRAKE),        # TTC = 2.1 s in (T_hb, T_b]
    (28.0, 5.0, Action.BRAKE),        # TTC = 4.0 s = T_b
    (29.0, 4.0, Action.MAINTAIN),     # TTC = 5.25 s > T_b, rule still fails: 25 - 12 - 15 < 0
])
def test_unsafe_acceleration_is_replaced_by_ttc_action(dx, closing, replacement):
    s = state(Scene(3.6, 27.0, ((dx, 3.6, 27.0 - closing),)))
    verdict = MODULE.pre_action(s, np.array([Action.ACCELERATE]))
    assert verdict.margin_m[0] <= 0
    assert verdict.unsafe[0]
    assert verdict.replacement[0] == replacement


def test_safe_action_is_not_replaced():
    s = state(Scene(3.6, 27.0, ((100.0, 3.6, 27.0),)))
    verdict = MODULE.pre_action(s, np.array([Action.ACCELERATE]))
    assert not verdict.unsafe[0] and verdict.margin_m[0] > 0


def test_unsafe_action_equal_to_its_replacement_is_not_an_override():
    s = state(Scene(3.6, 27.0, ((18.0, 3.6, 22.0),)))
    verdict = MODULE.pre_action(s, np.array([Action.HARD_BRAKE]))
    assert verdict.margin_m[0] <= 0 and not verdict.unsafe[0]


def test_lane_change_into_closing_rear_vehicle_is_caught():
    # a car 20 m behind in the left lane, 6 m/s faster
    s = state(Scene(3.6, 26.0, ((-20.0, 7.2, 32.0),)))
    left = MODULE.pre_action(s, np.array([Action.MAINTAIN_LEFT]))
    keep = MODULE.pre_action(s, np.array([Action.MAINTAIN]))
    right = MODULE.pre_action(s, np.array([Action.MAINTAIN_RIGHT]))
    assert left.unsafe[0] and left.replacement[0] == Action.MAINTAIN
    assert not keep.unsafe[0] and not right.unsafe[0]


def test_post_action_static_violation_and_collision():
    close = state(Scene(3.6, 27.0, ((19.0, 3.6, 25.0),)))
    far = state(Scene(3.6, 27.0, ((80.0, 3.6, 25.0),)))
    a = np.array([Action.MAINTAIN])
    assert MODULE.post_action(far, a, close, np.array([False])).violation[0]
    assert not MODULE.post_action(close, a, far, np.array([False])).violation[0]
    verdict = MODULE.post_action(close, a, far, np.array([True]))
    assert verdict.violation[0] and verdict.margin_m[0] == -np.inf and verdict.exclusive
    assert slot_index("FC", "dx") == 5


def test_compiled_check_equals_reference_on_random_states():
    from safelane.rl.agent.safety import reference_pre_action

    sim = HighwaySim(512, CFG)
    _, states = sim.reset(seeds=range(512))
    rng = np.random.default_rng(0)
    for _ in range(30):
        actions = rng.integers(0, 8, 512)
        fast = MODULE.pre_action(states, actions)
        ref = reference_pre_action(states, actions, CFG)
        np.testing.assert_array_equal(fast.unsafe, ref.unsafe)
        np.testing.assert_array_equal(fast.replacement, ref.replacement)
        np.testing.assert_allclose(fast.margin_m, ref.margin_m, rtol=1e-12, atol=1e-9)
        states = sim.step(actions).states


@pytest.mark.parametrize(("brake_ttc_s", "replacement"), [(4.0, Action.BRAKE), (3.9, Action.MAINTAIN)])
def test_pre_action_reads_the_configured_brake_ttc(brake_ttc_s, replacement):
    # TTC = (28 - 8) / 5 = 4.0 s: braking with the default T_b = 4 s, maintain once T_b is below it
    from dataclasses import replace

    from safelane.rl.agent.safety import reference_pre_action

    cfg = replace(CFG, rule=replace(CFG.rule, brake_ttc_s=brake_ttc_s))
    module = HandcraftedSafety(cfg, penalty=10.0)
    assert module.check_params.brake_ttc_s == brake_ttc_s
    s, a = state(Scene(3.6, 27.0, ((28.0, 3.6, 22.0),))), np.array([Action.ACCELERATE])
    verdict = module.pre_action(s, a)
    assert verdict.unsafe[0] and verdict.replacement[0] == replacement
    assert reference_pre_action(s, a, cfg).replacement[0] == replacement


def test_pre_action_reads_the_configured_rear_gap():
    # the lane change of test_lane_change_into_closing_rear_vehicle_is_caught: the predicted rear gap is
    # 20 - 6 = 14 m closing at 6 m/s, margin 14 - T_min * 6 - d_min: -10 m by default, 14 m with zeros
    from dataclasses import replace

    cfg = replace(CFG, rule=replace(CFG.rule, rear_gap_m=0.0, rear_time_s=0.0))
    module = HandcraftedSafety(cfg, penalty=10.0)
    assert (module.check_params.rear_gap_m, module.check_params.rear_time_s) == (0.0, 0.0)
    s = state(Scene(3.6, 26.0, ((-20.0, 7.2, 32.0),)))
    assert MODULE.pre_action(s, np.array([Action.MAINTAIN_LEFT])).unsafe[0]
    assert not module.pre_action(s, np.array([Action.MAINTAIN_LEFT])).unsafe[0]
