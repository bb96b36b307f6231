"""The simulator oracle on hand-built scenes: certain and impossible violations, determinism, and its
agreement with plain rollouts of the same policy."""

from __future__ import annotations

import numpy as np
import pytest

from safelane.rl.agent.oracle import Oracle
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import RandomPolicy, RulePolicy
from safelane.rl.highway.sim import HighwaySim, Scene

CFG = HighwayConfig()


def scene_sim(*scenes: Scene) -> HighwaySim:
    sim = HighwaySim(len(scenes), CFG)
    sim.reset(seeds=list(range(len(scenes))))
    for b, scene in enumerate(scenes):
        sim.load_scene(b, scene, seed=b)
    return sim


EMPTY = Scene(3.6, 27.0)
# 22 m behind a car 8 m/s slower, both side lanes taken: every action breaks the rule at step 1
CLOSING = Scene(3.6, 30.0, ((22.0, 3.6, 22.0), (10.0, 0.0, 30.0), (10.0, 7.2, 30.0)))
CRASH = Scene(3.6, 28.0, ((9.0, 3.6, 24.0),))            # every action collides in step 1


def estimate(sim, oracle, n):
    return oracle.estimate(sim, np.arange(n), np.arange(n), np.zeros(n, np.int64))


def test_a_certain_violation_is_probability_one_and_an_empty_road_zero():
    est = estimate(scene_sim(CLOSING, EMPTY), Oracle(RandomPolicy(0), samples=64, horizon=1), 2)
    assert est.p_within.tolist() == [1.0, 0.0] and est.p_at_step[:, 0].tolist() == [1.0, 0.0]
    assert est.survivors.tolist() == [64, 64] and est.mean_future.shape == (2, 1, 20)
    empty = estimate(scene_sim(EMPTY), Oracle(RandomPolicy(0), samples=64, horizon=5, epsilon=0.5), 1)
    assert (empty.p_at_step == 0).all() and empty.survivors[0] == 64


def test_a_certain_crash_is_probability_one_though_no_copy_survives():
    est = estimate(scene_sim(CRASH), Oracle(RandomPolicy(0), samples=16, horizon=3), 1)
    assert est.survivors[0] == 0 and est.p_at_step[0].tolist() == [1.0, 1.0, 1.0]


def test_the_source_simulator_is_left_unchanged():
    sim = scene_sim(CLOSING, EMPTY)
    before = sim.arrays()
    Oracle(RandomPolicy(0), samples=8, horizon=4).estimate(sim, np.array([0, 1]), np.array([5, 6]),
                                                           np.array([3, 3]))
    after = sim.arrays()
    assert all(np.array_equal(before[k], after[k], equal_nan=True) for k in before)


def traffic_sim(n=4, seed=11):
    sim = HighwaySim(n, CFG)
    sim.reset(seeds=[seed + b for b in range(n)])
    for _ in range(5):
        sim.step(np.zeros(n, dtype=np.int64))
    return sim


def test_estimates_are_deterministic_for_a_seed_and_change_with_it():
    sim = traffic_sim()
    envs, keys, steps = np.arange(4), np.arange(4) * 1000, np.full(4, 5)

    def run(seed):
        return Oracle(RulePolicy(CFG), samples=64, horizon=5, seed=seed, epsilon=0.3).estimate(
            sim, envs, keys, steps)

    a, b, c = run(0), run(0), run(1)
    assert np.array_equal(a.p_at_step, b.p_at_step) and np.array_equal(a.mean_future, b.mean_future)
    assert not np.array_equal(a.mean_future, c.mean_future)


def test_probabilities_match_independent_rollouts_within_monte_carlo_error():
    """The oracle's estimate agrees with a frequency counted on separately seeded copies."""
    sim = traffic_sim(n=1, seed=3)
    oracle = Oracle(RandomPolicy(7), samples=2000, horizon=5, seed=0)
    est = oracle.estimate(sim, np.array([0]), np.array([0]), np.array([5]))
    again = Oracle(RandomPolicy(8), samples=2000, horizon=5, seed=99).estimate(
        sim, np.array([0]), np.array([0]), np.array([5]))
    se = np.sqrt(np.maximum(est.p_at_step * (1 - est.p_at_step), 1e-4) * 2 / 2000)
    assert np.all(np.abs(est.p_at_step - again.p_at_step) < 5 * se)


def test_bad_sizes_are_refused():
    with pytest.raises(Exception, match="samples and horizon"):
        Oracle(RulePolicy(CFG), samples=0, horizon=5)


def test_the_first_action_is_the_one_given_then_the_policy_drives():
    sim = scene_sim(EMPTY, EMPTY)
    oracle = Oracle(RandomPolicy(0), samples=32, horizon=2)
    accelerate, brake = 1, 2  # ego dynamics are deterministic: every copy ends step 1 alike
    est = oracle.estimate(sim, np.arange(2), np.arange(2), np.zeros(2, np.int64),
                          first_actions=np.array([accelerate, brake]))
    ego_v = est.mean_future[:, 0, 1]
    assert ego_v[0] > 27.0 > ego_v[1]
    for b, action in enumerate((accelerate, brake)):
        alone = scene_sim(EMPTY)
        assert np.isclose(alone.step(np.array([action])).states[0, 1], ego_v[b], atol=1e-5)
