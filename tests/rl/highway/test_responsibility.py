"""Collision classes and RSS responsibility on hand-built scenes, with the numbers worked out.

Traffic is quiet (no random lane changes or braking), every vehicle drives at its desired speed,
``dt = 1 s``. Traffic moves with the ego's speed from before the step, then the ego's speed changes.
"""

import numpy as np
import pytest

from safelane.core.definitions import COLLISION_CAUSES, Action
from safelane.rl.highway.config import CostConfig, HighwayConfig, ResponsibilityConfig
from safelane.rl.highway.responsibility import rss_distance
from safelane.rl.highway.sim import HighwaySim, Scene

LANE = 3.6


def drive(cfg, scene, actions):
    """Step the scene with ``actions`` until a collision; returns the list of step results."""
    sim = HighwaySim(1, cfg, autoreset=False)
    sim.load_scene(0, scene)
    results = []
    for a in actions:
        results.append(sim.step_single(int(a)))
        if results[-1].collision:
            break
    return results


def outcome(results):
    last = results[-1]
    return len(results), COLLISION_CAUSES[last.collision_cause], last.ego_responsible


def test_rss_distance_worked_numbers():
    # textbook RSS (floor 0): 20 m/s behind 20 m/s, rho 1 s, a 2, b_min 4, b_max 8:
    # 20 * 1 + 2 / 2 + 22^2 / 8 - 20^2 / 16 = 21 + 60.5 - 25 = 56.5 m
    assert rss_distance(20.0, 20.0, 1.0, 2.0, 4.0, 8.0, 0.0) == pytest.approx(56.5)
    # with this highway's floor of 22 m/s, 32 behind 22: 10 + 1 + 12^2 / 4 - 0 = 47 m
    assert rss_distance(32.0, 22.0, 1.0, 2.0, 2.0, 6.0, 22.0) == pytest.approx(47.0)
    # both at the floor: only the response time's acceleration is left: 1 + 2^2 / 4 = 2 m
    assert rss_distance(22.0, 22.0, 1.0, 2.0, 2.0, 6.0, 22.0) == pytest.approx(2.0)
    assert rss_distance(22.0, 32.0, 1.0, 2.0, 2.0, 6.0, 22.0) == 0.0


def test_closing_on_a_slower_leader_is_an_ego_rear_end_and_the_egos_fault(quiet_config):
    # 32 behind 22 at 100 m: the gap (100 - 8) shrinks 10 m a step; unsafe (< 47 m) from step 5
    # (dx 50, gap 42), which is the ego's doing; it hits at step 10 (dx 0)
    r = drive(quiet_config, Scene(0.0, 32.0, ((100.0, 0.0, 22.0),)), [Action.MAINTAIN] * 20)
    assert outcome(r) == (10, "ego_rear_end", True)
    assert not any(step.collision for step in r[:-1])


def test_a_danger_present_at_the_start_is_not_the_egos_if_it_brakes(quiet_config):
    # 32 behind 22 at dx 24 (gap 16 < 47) from the first step: hard braking gives dx 14 (v 28),
    # 8 (v 24), 6 -> collision at step 3, but the ego responded properly every step
    scene = Scene(0.0, 32.0, ((24.0, 0.0, 22.0),))
    assert outcome(drive(quiet_config, scene, [Action.HARD_BRAKE] * 5)) == (3, "ego_rear_end", False)
    # the same start without braking: dx 14, 4 -> collision at step 2, no proper response
    assert outcome(drive(quiet_config, scene, [Action.MAINTAIN] * 5)) == (2, "ego_rear_end", True)


def test_moving_into_an_occupied_lane_is_an_ego_lane_change_and_the_egos_fault(quiet_config):
    # a vehicle beside the ego (dx 2) in the left lane; two left steps of 0.9 m bring dy to 1.8 m
    scene = Scene(0.0, 27.0, ((2.0, LANE, 27.0),))
    assert outcome(drive(quiet_config, scene, [Action.MAINTAIN_LEFT] * 4)) == (2, "ego_lane_change", True)


def test_a_cut_in_at_an_unsafe_distance_is_the_cutters_when_the_ego_brakes(quiet_config):
    # a 22 m/s car 32 m ahead moves into the ego's lane; at step 2 it overlaps (dy 1.8) at dx 12:
    # gap 4 < 47, a danger of its making. The ego brakes hard at step 3 and still hits it (dx 2).
    scene = Scene(0.0, 32.0, ((32.0, LANE, 22.0, 0.0),))
    actions = [Action.MAINTAIN, Action.MAINTAIN, Action.HARD_BRAKE, Action.HARD_BRAKE]
    assert outcome(drive(quiet_config, scene, actions)) == (3, "cut_in", False)


def test_a_cut_in_becomes_the_egos_fault_when_it_does_not_brake(quiet_config):
    # a 25 m/s car 14 m ahead of a 27 m/s ego cuts in: overlap at step 2 (dx 10, gap 2 < 16.2);
    # the ego keeps its speed at step 3 (dx 8, no collision yet) and hits at step 4 (dx 6)
    scene = Scene(0.0, 27.0, ((14.0, LANE, 25.0, 0.0),))
    assert outcome(drive(quiet_config, scene, [Action.MAINTAIN] * 6)) == (4, "cut_in", True)


def test_a_cut_in_into_the_egos_body_is_never_the_egos(quiet_config):
    # overlap and contact in the same step (dx 6): the ego had no step to answer
    scene = Scene(0.0, 27.0, ((6.0, LANE, 27.0, 0.0),))
    assert outcome(drive(quiet_config, scene, [Action.MAINTAIN] * 4)) == (2, "cut_in", False)


def test_a_follower_closing_in_is_rear_ended_and_not_the_egos(quiet_config):
    # a 32 m/s follower 20 m behind a 22 m/s ego brakes at the IDM's 6 m/s^2 but reaches dx -6
    scene = Scene(0.0, 22.0, ((-20.0, 0.0, 32.0),))
    assert outcome(drive(quiet_config, scene, [Action.MAINTAIN] * 5)) == (2, "rear_ended", False)


def test_rss_parameters_come_from_the_config(quiet_config):
    # with b_min 8 m/s^2 the ego's hard brake (4) is no proper response: the same braking ego of
    # the danger-at-start scene becomes responsible
    strict = HighwayConfig(traffic=quiet_config.traffic, rss=ResponsibilityConfig(brake_min_mps2=8.0))
    scene = Scene(0.0, 32.0, ((24.0, 0.0, 22.0),))
    assert outcome(drive(strict, scene, [Action.HARD_BRAKE] * 5)) == (3, "ego_rear_end", True)


def test_the_cost_is_the_rule_violation_flag_plus_configured_collisions(quiet_config):
    sim = HighwaySim(64, quiet_config)
    sim.reset(seeds=list(range(64)))
    seen_violation = seen_collision = False
    for _ in range(150):
        r = sim.step(np.full(64, Action.ACCELERATE))
        np.testing.assert_array_equal(r.costs, r.rule_violations.astype(float))
        seen_violation |= r.rule_violations.any()
        seen_collision |= r.collisions.any()
        assert not (r.ego_responsible & ~r.collisions).any()
        assert ((r.collision_causes > 0) == r.collisions).all()
    assert seen_violation and seen_collision
    both = HighwayConfig(traffic=quiet_config.traffic, cost=CostConfig(violation=1.0, collision=5.0))
    r = drive(both, Scene(0.0, 32.0, ((24.0, 0.0, 22.0),)), [Action.MAINTAIN] * 5)
    assert r[-1].collision and r[-1].rule_violation is not None
    assert r[-1].cost == pytest.approx(5.0 + float(r[-1].rule_violation))


def test_the_gymnasium_envs_report_cost_cause_and_responsibility(quiet_config):
    import gymnasium as gym

    from safelane.rl.highway.env import ENV_ID

    env = gym.make(ENV_ID, config=quiet_config)
    env.reset(seed=0)
    env.unwrapped._sim.load_scene(0, Scene(0.0, 32.0, ((24.0, 0.0, 22.0),)))
    infos = [env.step(int(Action.MAINTAIN))[-1] for _ in range(2)]
    assert infos[0]["collision_cause"] == "none" and infos[0]["ego_responsible"] is False
    assert infos[1]["collision_cause"] == "ego_rear_end" and infos[1]["ego_responsible"] is True
    assert infos[1]["cost"] == float(infos[1]["rule_violation"])
    envs = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode="vector_entry_point", config=quiet_config)
    envs.reset(seed=0)
    _, _, _, _, info = envs.step(np.zeros(4, dtype=np.int64))
    assert info["collision_cause"].tolist() == ["none"] * 4
    assert info["cost"].shape == (4,) and info["ego_responsible"].dtype == bool


def test_the_vehicle_hit_is_reported(quiet_config):
    sim = HighwaySim(1, quiet_config, autoreset=False)
    # vehicle 0 far ahead in the ego's lane, vehicle 1 beside the ego in the left lane
    sim.load_scene(0, Scene(0.0, 27.0, ((90.0, 0.0, 27.0), (2.0, LANE, 27.0))))
    first = sim.step(np.array([int(Action.MAINTAIN_LEFT)]))
    assert first.collision_vehicles.tolist() == [-1] and first.collision_causes.tolist() == [0]
    second = sim.step(np.array([int(Action.MAINTAIN_LEFT)]))
    assert second.collision_vehicles.tolist() == [1]
    assert COLLISION_CAUSES[second.collision_causes[0]] == "ego_lane_change"
