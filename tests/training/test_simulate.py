"""The simulate pipeline: exact episode counts, bins that add up, and a plausible calibration."""

import pytest

from safelane.core.errors import ConfigError
from safelane.training.simulate import SimulateConfig, format_table, run_simulate


def test_runs_exactly_the_requested_episodes():
    report = run_simulate(SimulateConfig(episodes=37, num_envs=8),
                          progress=False)
    assert report.overall.episodes == 37
    assert sum(d.episodes for d in report.densities) == 37
    assert sum(d.collisions for d in report.densities) == report.overall.collisions
    assert "all" in format_table(report)
    assert report.to_dict()["overall"]["episodes"] == 37


def test_rule_collides_less_than_random():
    kwargs = {"episodes": 64, "num_envs": 64, "seed": 1}
    rule = run_simulate(SimulateConfig(policy="rule", **kwargs), progress=False)
    random = run_simulate(SimulateConfig(policy="random", **kwargs), progress=False)
    assert rule.overall.collision_rate < random.overall.collision_rate
    assert rule.overall.mean_speed_mps > random.overall.mean_speed_mps


def test_same_seed_same_report():
    cfg = SimulateConfig(episodes=16, num_envs=4, seed=9, policy="random")
    a, b = run_simulate(cfg, progress=False), run_simulate(cfg, progress=False)
    assert a.densities == b.densities


@pytest.mark.parametrize("kwargs", [{"episodes": 0}, {"num_envs": 0}, {"bin_width": 0}])
def test_bad_arguments(kwargs):
    with pytest.raises(ConfigError):
        SimulateConfig(**kwargs)


def test_unknown_policy():
    with pytest.raises(ConfigError, match="unknown policy"):
        run_simulate(SimulateConfig(policy="greedy", episodes=1), progress=False)
