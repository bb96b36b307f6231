"""Typed configuration of the highway simulator, its traffic, reward and safety rule.

Defaults are those of docs/simulator.md and docs/agent.md; where the paper is silent the value is a documented
default, never a constant buried in code. Every config validates itself on construction and raises
:class:`~safelane.core.errors.ConfigError` with one line naming the field.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

from safelane.core.errors import ConfigError

SPAWN_EDGE_GAP_M = 1.0
"""Reset keeps a vehicle's body this far from its spawn cell's edges, so neighbours never overlap [m]."""


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


def _check_finite(obj: object) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if isinstance(value, float | int) and not isinstance(value, bool):
            _require(math.isfinite(value), f"{type(obj).__name__}.{f.name} must be finite, got {value}")


@dataclass(frozen=True)
class TrafficConfig:
    """Behaviour of the traffic vehicles (IDM longitudinal control, random lane changes, braking)."""

    count_min: int = 5
    """Fewest traffic vehicles in an episode (the count is drawn uniformly per episode)."""
    count_max: int = 25
    """Most traffic vehicles in an episode."""
    speed_choices_mps: tuple[float, ...] = (22.0, 24.0, 26.0, 28.0, 30.0, 32.0)
    """Desired (maximum) speeds a traffic vehicle draws from at reset [m/s]."""
    speed_min_mps: float = 22.0
    """Floor of traffic speed; hard braking and following never go below it [m/s]. The default equals
    the ego's minimum speed, so a lane-keeping ego can always match the car ahead."""
    idm_accel_mps2: float = 1.5
    """IDM maximum acceleration of a normal driver [m/s^2]."""
    idm_comfort_decel_mps2: float = 2.0
    """IDM comfortable deceleration b [m/s^2]."""
    idm_time_headway_s: float = 1.5
    """IDM desired time headway T of a normal driver [s]."""
    idm_min_gap_m: float = 4.0
    """IDM jam distance s0 (bumper to bumper) of a normal driver [m]."""
    max_decel_mps2: float = 6.0
    """Strongest deceleration the IDM may command [m/s^2]."""
    aggressive_share: float = 0.2
    """Share of drivers that are aggressive: short headway and cut-ins with small gaps."""
    aggressive_time_headway_s: float = 0.8
    """IDM time headway of an aggressive driver [s]."""
    aggressive_min_gap_m: float = 2.0
    """IDM jam distance of an aggressive driver [m]."""
    lane_change_rate_per_s: float = 0.02
    """Probability per second that a driver starts a spontaneous lane change."""
    blocked_lane_change_rate_per_s: float = 0.25
    """Probability per second of a lane change when blocked by a slower leader within 60 m."""
    front_gap_accept_m: float = 25.0
    """Normal drivers change lanes only with at least this gap ahead in the target lane [m]."""
    rear_gap_accept_m: float = 25.0
    """Normal drivers change lanes only with at least this gap behind in the target lane [m]."""
    aggressive_gap_accept_m: float = 12.0
    """Front and rear gap an aggressive driver accepts for a cut-in [m]."""
    gap_accept_time_s: float = 2.0
    """Normal drivers also want this many seconds of closing speed to the target lane's vehicles [s]."""
    aggressive_gap_accept_time_s: float = 1.0
    """Seconds of closing speed an aggressive driver adds to its gaps [s]."""
    hard_brake_rate_per_s: float = 0.002
    """Probability per second that a driver starts an unprovoked hard-braking event."""
    hard_brake_decel_mps2: float = 4.0
    """Deceleration of a hard-braking event [m/s^2]."""
    hard_brake_duration_s: float = 2.0
    """Duration of a hard-braking event [s]."""
    spawn_cell_m: float = 24.0
    """Reset places vehicles in cells of this length, at most one per cell and lane [m]."""
    spawn_ego_clearance_m: float = 40.0
    """No vehicle is placed within this distance of the ego in the ego's lane at reset [m]."""

    def __post_init__(self) -> None:
        _check_finite(self)
        _require(self.count_min >= 0, f"traffic count_min must be >= 0, got {self.count_min}")
        _require(
            self.count_max >= self.count_min,
            f"traffic range {self.count_min}:{self.count_max} is empty (max < min)",
        )
        _require(len(self.speed_choices_mps) > 0, "traffic speed_choices_mps is empty")
        for value in self.speed_choices_mps:
            _require(
                math.isfinite(value) and value > 0, f"traffic speeds must be positive, got {value}"
            )
        _require(0.0 <= self.aggressive_share <= 1.0, "traffic aggressive_share must be in [0, 1]")
        for name in ("lane_change_rate_per_s", "blocked_lane_change_rate_per_s",
                     "hard_brake_rate_per_s"):
            _require(0.0 <= getattr(self, name) <= 1.0, f"traffic {name} must be in [0, 1]")
        for name in ("idm_accel_mps2", "idm_comfort_decel_mps2", "idm_time_headway_s",
                     "max_decel_mps2", "spawn_cell_m"):
            _require(getattr(self, name) > 0, f"traffic {name} must be > 0")
        for name in ("idm_min_gap_m", "aggressive_time_headway_s", "aggressive_min_gap_m",
                     "front_gap_accept_m", "rear_gap_accept_m", "aggressive_gap_accept_m",
                     "hard_brake_decel_mps2", "hard_brake_duration_s", "spawn_ego_clearance_m",
                     "speed_min_mps", "gap_accept_time_s", "aggressive_gap_accept_time_s"):
            _require(getattr(self, name) >= 0, f"traffic {name} must be >= 0")


@dataclass(frozen=True)
class RewardConfig:
    """Reward of the paper's eqs. (2)-(4) plus a collision penalty.

    The desired values are chosen "subject to traffic" as follows: ``v_des`` is the ego's maximum
    speed when the lane ahead is free within ``lead_lookahead_m`` and the leader's speed (clipped to
    the ego's speed range) otherwise; ``y_des`` is the centre of the lane the ego occupies;
    ``d_safe = gap_min_m + gap_time_s * max(v_ego - v_lead, 0)``.
    """

    lead_lookahead_m: float = 60.0
    """A leader closer than this sets the desired speed [m]."""
    gap_min_m: float = 20.0
    """Constant part of the safe distance d_safe [m]."""
    gap_time_s: float = 3.0
    """Closing-speed part of d_safe: seconds of closing speed added to gap_min_m [s]."""
    collision_penalty: float = 100.0
    """Subtracted from the reward on the step of a collision (ends the episode)."""

    def __post_init__(self) -> None:
        _check_finite(self)
        _require(self.gap_min_m > 0, "reward gap_min_m must be > 0")
        for name in ("lead_lookahead_m", "gap_time_s", "collision_penalty"):
            _require(getattr(self, name) >= 0, f"reward {name} must be >= 0")


@dataclass(frozen=True)
class SafetyRuleConfig:
    """The static safety rule of the paper's eq. (static) and the time-to-collision thresholds."""

    front_time_s: float = 3.0
    """T_min for a front vehicle: seconds of closing speed the gap must cover [s]."""
    front_gap_m: float = 15.0
    """d_min for a front vehicle [m]."""
    rear_time_s: float = 1.5
    """T_min for a rear vehicle in a target lane [s]."""
    rear_gap_m: float = 15.0
    """d_min for a rear vehicle in a target lane [m]."""
    hard_brake_ttc_s: float = 2.0
    """T_hb: a time to collision at or below this selects hard braking [s]."""
    brake_ttc_s: float = 4.0
    """T_b: a time to collision in (T_hb, T_b] selects braking; above it, maintain [s]."""

    def __post_init__(self) -> None:
        _check_finite(self)
        for f in fields(self):
            _require(getattr(self, f.name) >= 0, f"safety {f.name} must be >= 0")
        _require(self.hard_brake_ttc_s <= self.brake_ttc_s, "safety needs hard_brake_ttc_s <= brake_ttc_s")


@dataclass(frozen=True)
class ResponsibilityConfig:
    """Responsibility-Sensitive Safety (Shalev-Shwartz et al. 2017) parameters of collision attribution.

    The RSS safe longitudinal distance between a rear vehicle at speed ``v_r`` and a front one at
    ``v_f`` is the gap the rear needs if it accelerates at ``accel_max_mps2`` for ``response_time_s``
    and then brakes at ``brake_min_mps2`` while the front brakes at ``brake_max_mps2``. On this highway
    nobody drives slower than the speed floor ``v_floor`` (the lower of the ego's and the traffic's
    minimum speeds), so braking ends there instead of at a stop (docs/simulator.md):
    ``max(0, (v_r - v_floor) rho + a rho^2 / 2 + (v_r + a rho - v_floor)^2 / (2 b_min)
    - (v_f - v_floor)^2 / (2 b_max))``, which is the textbook formula when ``v_floor = 0``.
    """

    response_time_s: float = 1.0
    """rho: the rear vehicle's response time (one decision step: the ego answers at its next action) [s]."""
    accel_max_mps2: float = 2.0
    """a_max,accel: the most the rear vehicle may accelerate during the response time (the ego's
    accelerate action) [m/s^2]."""
    brake_min_mps2: float = 2.0
    """b_min: the braking a proper response commits to (the ego's brake action; its hard brake is
    more) [m/s^2]."""
    brake_max_mps2: float = 6.0
    """b_max: the hardest the front vehicle may brake (the traffic's strongest IDM deceleration)
    [m/s^2]."""

    def __post_init__(self) -> None:
        _check_finite(self)
        for name in ("response_time_s", "accel_max_mps2"):
            _require(getattr(self, name) >= 0, f"rss {name} must be >= 0")
        for name in ("brake_min_mps2", "brake_max_mps2"):
            _require(getattr(self, name) > 0, f"rss {name} must be > 0")


@dataclass(frozen=True)
class CostConfig:
    """The per-step cost of constrained RL (``info["cost"]``, the safety-gymnasium convention)."""

    violation: float = 1.0
    """Cost of a step after which the static rule fails for the front vehicle (``rule_violation``)."""
    collision: float = 0.0
    """Cost added on the step of a collision (0: the cost counts rule violations only)."""

    def __post_init__(self) -> None:
        _check_finite(self)
        for name in ("violation", "collision"):
            _require(getattr(self, name) >= 0, f"cost {name} must be >= 0")


@dataclass(frozen=True)
class HighwayConfig:
    """The three-lane highway: geometry, ego dynamics, sensing, episode length."""

    dt_s: float = 1.0
    """Decision step [s]."""
    episode_steps: int = 200
    """Steps before truncation (a time limit, not a crash)."""
    n_lanes: int = 3
    """Number of lanes; lane 0 is the rightmost."""
    lane_width_m: float = 3.6
    """Lane width [m]."""
    ego_speed_min_mps: float = 22.0
    """Lower clip of the ego speed [m/s]."""
    ego_speed_max_mps: float = 32.0
    """Upper clip of the ego speed [m/s]."""
    accel_mps2: float = 2.0
    """Acceleration of the accelerate action [m/s^2]."""
    brake_mps2: float = 2.0
    """Deceleration of the brake actions [m/s^2]."""
    hard_brake_mps2: float = 4.0
    """Deceleration of the hard-brake action [m/s^2]."""
    lateral_step_m: float = 0.9
    """Lateral displacement of one lateral action (a lane change takes lane_width / this steps) [m]."""
    collision_length_m: float = 8.0
    """Collision when |dx| is below this (centre to centre) ... [m]."""
    collision_width_m: float = 2.7
    """... and |dy| is below this [m]."""
    sensing_range_m: float = 120.0
    """Vehicles farther than this are not seen; empty slots read this distance [m]."""
    wrap_m: float = 240.0
    """Traffic lives on a ring of length 2 * wrap_m centred on the ego [m]."""
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    """Traffic behaviour."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """Reward terms."""
    rule: SafetyRuleConfig = field(default_factory=SafetyRuleConfig)
    """The static safety rule (used for ``info['rule_violation']`` and by the safety modules)."""
    rss: ResponsibilityConfig = field(default_factory=ResponsibilityConfig)
    """RSS parameters of ``info['ego_responsible']`` (who is responsible for a collision)."""
    cost: CostConfig = field(default_factory=CostConfig)
    """The per-step cost ``info['cost']``."""

    def __post_init__(self) -> None:
        _check_finite(self)
        _require(self.n_lanes >= 1, f"n_lanes must be >= 1, got {self.n_lanes}")
        _require(self.lane_width_m > 0, f"lane_width_m must be > 0, got {self.lane_width_m}")
        _require(self.dt_s > 0, f"dt_s must be > 0, got {self.dt_s}")
        _require(self.episode_steps >= 1, f"episode_steps must be >= 1, got {self.episode_steps}")
        _require(
            0 < self.ego_speed_min_mps <= self.ego_speed_max_mps,
            "need 0 < ego_speed_min_mps <= ego_speed_max_mps",
        )
        for name in ("accel_mps2", "brake_mps2", "hard_brake_mps2", "lateral_step_m",
                     "collision_length_m", "collision_width_m"):
            _require(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        _require(self.lateral_step_m > 0, "lateral_step_m must be > 0")
        _require(self.sensing_range_m > 0, "sensing_range_m must be > 0")
        _require(
            self.wrap_m >= 2 * self.sensing_range_m,
            "wrap_m must be at least twice sensing_range_m so that wrap-around is never seen",
        )
        min_cell = self.collision_length_m + 2 * SPAWN_EDGE_GAP_M
        _require(
            self.traffic.spawn_cell_m >= min_cell,
            f"traffic spawn_cell_m must be >= {min_cell} (collision length plus edge gaps)",
        )
        capacity = self.traffic_capacity
        _require(
            self.traffic.count_max <= capacity,
            f"traffic count_max {self.traffic.count_max} exceeds what the road holds ({capacity} "
            f"vehicles on {self.n_lanes} lane(s) of {2 * self.wrap_m:.0f} m)",
        )

    @property
    def traffic_capacity(self) -> int:
        """Most traffic vehicles reset can place without overlap (cells minus the ego's clearance)."""
        cells_per_lane = int(2 * self.wrap_m // self.traffic.spawn_cell_m)
        blocked = int(math.ceil(2 * self.traffic.spawn_ego_clearance_m / self.traffic.spawn_cell_m)) + 1
        return max(0, self.n_lanes * cells_per_lane - blocked)

    @property
    def road_max_y_m(self) -> float:
        """Lateral position of the leftmost lane centre [m]."""
        return (self.n_lanes - 1) * self.lane_width_m

    def to_dict(self) -> dict:
        """The resolved config as plain JSON-serialisable data."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "highway config") -> HighwayConfig:
        """Rebuild a config from :meth:`to_dict` output, validated strictly (unknown keys are an error)."""
        from safelane.core.records import parse_record

        return parse_record(cls, data, where, ConfigError)

