"""Ego dynamics, lateral motion, collision geometry and wrap-around, with worked numbers."""

import numpy as np
import pytest

from safelane.core.definitions import Action, slot_index
from safelane.rl.highway.sim import HighwaySim, Scene

FC_DX, FC_DV = slot_index("FC", "dx"), slot_index("FC", "dv")


def one_step(config, scene, action):
    sim = HighwaySim(1, config, autoreset=False)
    sim.load_scene(0, scene)
    return sim, sim.step(np.array([int(action)]))


@pytest.mark.parametrize(
    ("action", "y_m", "v_mps"),
    [
        (Action.MAINTAIN, 3.6, 27.0),
        (Action.ACCELERATE, 3.6, 29.0),
        (Action.BRAKE, 3.6, 25.0),
        (Action.HARD_BRAKE, 3.6, 23.0),
        (Action.MAINTAIN_LEFT, 4.5, 27.0),
        (Action.MAINTAIN_RIGHT, 2.7, 27.0),
        (Action.BRAKE_LEFT, 4.5, 25.0),
        (Action.BRAKE_RIGHT, 2.7, 25.0),
    ],
)
def test_one_step_of_each_action(quiet_config, action, y_m, v_mps):
    # A car 50 m ahead at 25 m/s: positions advance with the *old* speeds (the paper's eq. 5),
    # so dx = 50 + (25 - 27) * 1 s = 48 whatever the action; dv uses the new ego speed.
    _, r = one_step(quiet_config, Scene(3.6, 27.0, ((50.0, 3.6, 25.0),)), action)
    state = r.states[0]
    assert state[0] == pytest.approx(y_m)
    assert state[1] == pytest.approx(v_mps)
    front = slot_index("FC" if y_m >= 2.7 else "FR", "dx")
    assert state[front] == pytest.approx(48.0)
    assert state[front + 1] == pytest.approx(25.0 - v_mps)


@pytest.mark.parametrize(("v0", "action", "v1"), [(31.0, Action.ACCELERATE, 32.0),
                                                  (23.0, Action.HARD_BRAKE, 22.0)])
def test_speed_is_clipped(quiet_config, v0, action, v1):
    _, r = one_step(quiet_config, Scene(3.6, v0), action)
    assert r.states[0, 1] == pytest.approx(v1)


def test_lane_change_takes_four_steps_and_stays_on_road(quiet_config):
    sim = HighwaySim(1, quiet_config, autoreset=False)
    sim.load_scene(0, Scene(0.0, 27.0))
    ys, lane_changes = [], []
    for _ in range(10):
        r = sim.step(np.array([Action.MAINTAIN_LEFT]))
        ys.append(r.states[0, 0])
        lane_changes.append(bool(r.lane_changes[0]))
    assert ys[:4] == pytest.approx([0.9, 1.8, 2.7, 3.6])
    assert ys[7] == pytest.approx(7.2)
    assert max(ys) == pytest.approx(7.2)  # the leftmost lane centre is the road's edge
    assert sum(lane_changes) == 2
    for _ in range(12):
        r = sim.step(np.array([Action.BRAKE_RIGHT]))
    assert r.states[0, 0] == pytest.approx(0.0)


@pytest.mark.parametrize(("dx", "collides"), [(7.9, True), (8.1, False), (-7.9, True), (-8.1, False)])
def test_longitudinal_collision_boundary(quiet_config, dx, collides):
    _, r = one_step(quiet_config, Scene(3.6, 27.0, ((dx, 3.6, 27.0),)), Action.MAINTAIN)
    assert bool(r.collisions[0]) is collides
    assert bool(r.terminations[0]) is collides
    assert not r.truncations[0]


@pytest.mark.parametrize(("dy", "collides"), [(2.6, True), (2.8, False), (-2.6, True), (-2.8, False)])
def test_lateral_collision_boundary(quiet_config, dy, collides):
    _, r = one_step(quiet_config, Scene(3.6, 27.0, ((0.0, 3.6 + dy, 27.0),)), Action.MAINTAIN)
    assert bool(r.collisions[0]) is collides


def test_collision_penalty_and_time_limit(quiet_config):
    _, r = one_step(quiet_config, Scene(3.6, 27.0, ((5.0, 3.6, 27.0),)), Action.MAINTAIN)
    assert r.reward_terms[0, 3] == -quiet_config.reward.collision_penalty
    _, r = one_step(quiet_config, Scene(3.6, 27.0, step=quiet_config.episode_steps - 1), Action.MAINTAIN)
    assert r.truncations[0] and not r.terminations[0]


def test_traffic_at_desired_speed_on_free_road_keeps_speed(quiet_config):
    sim = HighwaySim(1, quiet_config, autoreset=False)
    sim.load_scene(0, Scene(3.6, 27.0, ((60.0, 7.2, 25.0),)))
    for _ in range(5):
        sim.step(np.array([Action.MAINTAIN]))
    kin = sim.kinematics()
    assert kin.dx_m[0, 0] == pytest.approx(60.0 - 5 * 2.0)
    assert kin.v_mps[0, 0] == pytest.approx(25.0)


def test_traffic_brakes_for_slower_leader(quiet_config):
    sim = HighwaySim(1, quiet_config, autoreset=False)
    sim.load_scene(0, Scene(0.0, 22.0, ((80.0, 7.2, 22.0), (60.0, 7.2, 32.0))))
    sim.step(np.array([Action.MAINTAIN]))
    assert sim.kinematics().v_mps[0, 1] < 32.0


def test_wrap_around_never_crosses_sensing_range():
    sim = HighwaySim(16)
    sim.reset(seeds=range(16))
    rng = np.random.default_rng(0)
    prev = sim.kinematics()
    for _ in range(400):
        r = sim.step(rng.integers(0, 8, 16))
        kin = sim.kinematics()
        same_episode = ~(r.terminations | r.truncations)
        jump = np.abs(kin.dx_m - prev.dx_m) > 100.0
        jump &= same_episode[:, None]
        assert np.all(np.abs(kin.dx_m[jump]) > sim.config.sensing_range_m)
        assert np.all(np.abs(prev.dx_m[jump]) > sim.config.sensing_range_m)
        assert np.nanmax(np.abs(kin.dx_m)) <= sim.config.wrap_m
        prev = kin


def test_reset_never_places_overlapping_vehicles():
    sim = HighwaySim(256)
    sim.reset(seeds=range(256))
    for _ in range(4):
        kin = sim.kinematics()
        ring = 2 * sim.config.wrap_m
        for b in range(256):
            n = kin.n_traffic[b]
            dx, y = kin.dx_m[b, :n], kin.y_m[b, :n]
            assert np.all((np.abs(dx) >= sim.config.collision_length_m)
                          | (np.abs(y - kin.ego_y_m[b]) >= sim.config.collision_width_m))
            d = np.abs(dx[:, None] - dx[None, :])
            d = np.minimum(d, ring - d)
            same_lane = np.abs(y[:, None] - y[None, :]) < 1e-9
            np.fill_diagonal(same_lane, False)
            assert np.all(d[same_lane] > sim.config.collision_length_m)
        sim.reset()


def test_traffic_count_is_drawn_within_range():
    sim = HighwaySim(512)
    sim.reset(seeds=range(512))
    n = sim.n_traffic
    assert n.min() == sim.config.traffic.count_min
    assert n.max() == sim.config.traffic.count_max
