import pytest

from safelane.rl.highway.config import HighwayConfig, TrafficConfig

QUIET_TRAFFIC = TrafficConfig(lane_change_rate_per_s=0.0, blocked_lane_change_rate_per_s=0.0,
                              hard_brake_rate_per_s=0.0)


@pytest.fixture
def quiet_config() -> HighwayConfig:
    """Traffic that never changes lanes or brakes at random: constant speed on a free road."""
    return HighwayConfig(traffic=QUIET_TRAFFIC)
