"""Slot assignment, sentinels and normalization on constructed scenes."""

import numpy as np
import pytest

from safelane.core.definitions import FEATURE_NAMES, slot_index
from safelane.rl.highway.sim import HighwaySim, Scene


def observe(config, scene):
    sim = HighwaySim(1, config, autoreset=False)
    return sim.load_scene(0, scene)


def slot(state, name):
    return tuple(state[slot_index(name, q)] for q in ("dx", "dv", "dy"))


def test_car_50m_ahead_in_left_lane_is_fl(quiet_config):
    _, state = observe(quiet_config, Scene(3.6, 27.0, ((50.0, 7.2, 30.0),)))
    assert slot(state, "FL") == pytest.approx((50.0, 3.0, 3.6))


def test_empty_slots_read_sentinels(quiet_config):
    _, state = observe(quiet_config, Scene(3.6, 27.0))
    assert slot(state, "FC") == pytest.approx((120.0, 5.0, 0.0))
    assert slot(state, "RC") == pytest.approx((-120.0, -5.0, 0.0))
    assert slot(state, "FL") == pytest.approx((120.0, 5.0, 3.6))
    assert slot(state, "RR") == pytest.approx((-120.0, -5.0, -3.6))


def test_missing_lane_reads_sentinel_with_its_offset(quiet_config):
    _, state = observe(quiet_config, Scene(0.0, 30.0, ((30.0, 3.6, 25.0),)))
    assert slot(state, "FR") == pytest.approx((120.0, 2.0, -3.6))
    assert slot(state, "RR") == pytest.approx((-120.0, -8.0, -3.6))
    assert slot(state, "FL") == pytest.approx((30.0, -5.0, 3.6))


def test_nearest_vehicle_wins_and_range_is_respected(quiet_config):
    traffic = ((60.0, 3.6, 25.0), (30.0, 3.6, 26.0), (-121.0, 0.0, 25.0), (-40.0, 0.0, 28.0),
               (-20.0, 7.2, 24.0))
    _, state = observe(quiet_config, Scene(3.6, 27.0, traffic))
    assert slot(state, "FC") == pytest.approx((30.0, -1.0, 0.0))
    assert slot(state, "RR") == pytest.approx((-40.0, 1.0, -3.6))
    assert slot(state, "RL") == pytest.approx((-20.0, -3.0, 3.6))


def test_vehicle_between_lanes_goes_to_nearest_lane(quiet_config):
    _, state = observe(quiet_config, Scene(3.6, 27.0, ((25.0, 6.3, 27.0), (35.0, 5.0, 27.0))))
    assert slot(state, "FC") == pytest.approx((35.0, 0.0, 1.4))
    assert slot(state, "FL") == pytest.approx((25.0, 0.0, 2.7))


def test_normalized_observation(quiet_config):
    obs, state = observe(quiet_config, Scene(3.6, 27.0, ((50.0, 7.2, 30.0),)))
    assert obs.dtype == np.float32
    assert obs[0] == pytest.approx(1.0)            # y / lane width
    assert obs[1] == pytest.approx(0.5)            # (v - 22) / 10
    fl = slot_index("FL", "dx")
    assert obs[fl:fl + 3] == pytest.approx([50 / 120, 0.3, 1.0])
    assert len(FEATURE_NAMES) == 20 and FEATURE_NAMES[fl] == "FL_dx"


def test_kernel_observation_is_the_affine_map_of_the_state():
    from safelane.rl.highway.observation import normalize_states

    sim = HighwaySim(32)
    obs, states = sim.reset(seeds=range(32))
    np.testing.assert_allclose(obs, normalize_states(states, sim.config), rtol=1e-6, atol=1e-6)
    r = sim.step(np.random.default_rng(0).integers(0, 8, 32))
    np.testing.assert_allclose(r.obs, normalize_states(r.states, sim.config), rtol=1e-6, atol=1e-6)
