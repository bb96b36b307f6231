"""Reward terms of the paper's eqs. (2)-(4) and their use in the simulator."""

import math

import numpy as np
import pytest

from safelane.core.definitions import Action
from safelane.rl.highway.reward import gap_reward, lane_reward, safe_distance, speed_reward
from safelane.rl.highway.sim import HighwaySim, Scene


def test_terms_worked_numbers():
    assert speed_reward(27.0, 27.0) == 0.0
    assert speed_reward(22.0, 32.0) == pytest.approx(math.exp(-10.0) - 1.0)
    assert lane_reward(4.5, 3.6) == pytest.approx(math.exp(-0.081) - 1.0)
    assert gap_reward(10.0, 20.0) == pytest.approx(math.exp(-0.5) - 1.0)
    assert gap_reward(25.0, 20.0) == 0.0
    assert safe_distance(27.0, 22.0, 20.0, 3.0) == pytest.approx(35.0)
    assert safe_distance(22.0, 27.0, 20.0, 3.0) == pytest.approx(20.0)


def test_terms_are_vectorized():
    v = np.array([22.0, 27.0, 32.0])
    assert speed_reward(v, 27.0).shape == (3,)
    assert np.all(gap_reward(np.array([5.0, 50.0]), np.array([20.0, 20.0])) <= 0)


def test_simulator_reward_matches_terms(quiet_config):
    # Leader 30 m ahead at 25 m/s; after maintaining: ego 27 m/s, dx 28 m.
    sim = HighwaySim(1, quiet_config, autoreset=False)
    sim.load_scene(0, Scene(3.6, 27.0, ((30.0, 3.6, 25.0),)))
    r = sim.step(np.array([Action.MAINTAIN]))
    speed, lane, gap, collision = r.reward_terms[0]
    assert speed == pytest.approx(speed_reward(27.0, 25.0))        # leader within 60 m sets v_des
    assert lane == pytest.approx(0.0)
    d_safe = safe_distance(27.0, 25.0, 20.0, 3.0)                    # 26 m
    assert gap == pytest.approx(gap_reward(28.0, d_safe))            # 28 > 26 -> 0
    assert collision == 0.0
    assert r.rewards[0] == pytest.approx(speed + lane + gap)


def test_free_road_desires_top_speed(quiet_config):
    sim = HighwaySim(1, quiet_config, autoreset=False)
    sim.load_scene(0, Scene(0.0, 30.0))
    r = sim.step(np.array([Action.MAINTAIN_LEFT]))
    assert r.reward_terms[0, 0] == pytest.approx(speed_reward(30.0, 32.0))
    assert r.reward_terms[0, 1] == pytest.approx(lane_reward(0.9, 0.0))
