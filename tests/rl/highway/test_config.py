"""Invalid configs and inputs are refused with one clear error."""

import math

import pytest

from safelane.core.errors import ConfigError
from safelane.rl.highway.config import HighwayConfig, RewardConfig, SafetyRuleConfig, TrafficConfig
from safelane.rl.highway.sim import HighwaySim


@pytest.mark.parametrize("kwargs", [
    {"n_lanes": 0}, {"lane_width_m": -3.6}, {"lane_width_m": 0.0}, {"dt_s": 0.0},
    {"dt_s": math.nan}, {"episode_steps": 0}, {"ego_speed_min_mps": 30.0, "ego_speed_max_mps": 20.0},
    {"collision_width_m": -1.0}, {"lateral_step_m": 0.0}, {"sensing_range_m": 200.0},
    {"wrap_m": math.inf},
])
def test_invalid_highway_values(kwargs):
    with pytest.raises(ConfigError):
        HighwayConfig(**kwargs)


def test_traffic_beyond_road_capacity_is_refused():
    with pytest.raises(ConfigError, match="exceeds what the road holds"):
        HighwayConfig(traffic=TrafficConfig(count_min=5, count_max=500))
    with pytest.raises(ConfigError, match="exceeds"):
        HighwayConfig(n_lanes=1, traffic=TrafficConfig(count_min=5, count_max=25))


@pytest.mark.parametrize("kwargs", [
    {"count_min": -1}, {"count_min": 10, "count_max": 5}, {"aggressive_share": 1.5},
    {"speed_choices_mps": ()}, {"speed_choices_mps": (22.0, math.nan)}, {"idm_accel_mps2": 0.0},
    {"hard_brake_rate_per_s": -0.1}, {"spawn_cell_m": math.nan},
])
def test_invalid_traffic_values(kwargs):
    with pytest.raises(ConfigError):
        TrafficConfig(**kwargs)


def test_invalid_rule_and_reward_values():
    with pytest.raises(ConfigError):
        SafetyRuleConfig(hard_brake_ttc_s=5.0, brake_ttc_s=4.0)
    with pytest.raises(ConfigError):
        RewardConfig(gap_min_m=0.0)


@pytest.mark.parametrize("n", [0, -3, 2.5, True])
def test_num_envs_must_be_positive_integer(n):
    with pytest.raises(ConfigError):
        HighwaySim(n)


def test_config_round_trips_through_dict():
    cfg = HighwayConfig(n_lanes=4, traffic=TrafficConfig(count_min=3, count_max=7))
    assert HighwayConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError):
        HighwayConfig.from_dict({"n_lane": 3})


def test_spawn_cells_must_fit_a_vehicle():
    with pytest.raises(ConfigError):
        HighwayConfig(traffic=TrafficConfig(spawn_cell_m=5.0))
