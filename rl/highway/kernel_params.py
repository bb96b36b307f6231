"""The kernels' columns and parameters: what :mod:`.kernel` reads from its arrays and its config row.

The column indices of the traffic array and of the step outputs, and :class:`KernelParams`, the config
values the kernels read, passed as a one-row structured array (:func:`as_record_array`).
"""

from __future__ import annotations

import functools
import typing
from typing import NamedTuple

import numpy as np

from safelane.rl.highway.config import HighwayConfig

# --- traffic columns ------------------------------------------------------------------------
V_DX, V_Y, V_V, V_VMAX, V_YTGT, V_BRAKE, V_AGG, V_ACC, V_NTGT = range(9)
V_OVERLAP, V_DANGER, V_CAUSE, V_EGO_CAUSED, V_NO_RESPONSE, N_VCOLS = range(9, 15)

# --- flag columns of the step output ----------------------------------------------------------
F_TERMINATED, F_TRUNCATED, F_COLLISION, F_VIOLATION, F_LANE_CHANGE, F_RESPONSIBLE, N_FLAGS = range(7)
# --- scalar columns: total reward, the terms of rl.reward.REWARD_TERMS, the cost ----------------
O_REWARD, O_SPEED, O_LANE, O_GAP, O_COLLISION, O_COST, N_SCALARS = range(7)

BLOCKED_LOOKAHEAD_M = 60.0
"""A leader closer than this and slower than the driver's desired speed makes it want to change lanes [m]."""
GEOMETRY_EPS_M = 1e-6
"""Lateral comparisons shrink the width by this much, so positions that are equal on paper but differ
by floating-point rounding (6.3 - 3.6 = 2.6999999999999997) do not count as overlapping [m]."""


class KernelParams(NamedTuple):
    """Every config value the kernels read, by name, built in one place (:meth:`from_config`).

    Field names follow the config's with their units; a ``traffic_``, ``reward_`` or ``rule_`` prefix
    marks the sub-config where the bare name would be ambiguous. Rates per second become
    probabilities per step (``*_prob_per_step`` = rate * dt) and the hard-brake duration a step
    count. The kernels take the tuple as a one-row structured array (:meth:`to_array`, the same fields
    in the same order) and read ``p.<field>``: numba unboxes an array argument in a fraction of the
    time it takes for a 43-field tuple, which matters for the one-environment fast path.
    """

    dt_s: float
    """Decision step [s]."""
    episode_steps: int
    """Steps before truncation."""
    n_lanes: int
    """Number of lanes; lane 0 is the rightmost."""
    lane_width_m: float
    """Lane width [m]."""
    ego_speed_min_mps: float
    """Lower clip of the ego speed [m/s]."""
    ego_speed_max_mps: float
    """Upper clip of the ego speed [m/s]."""
    accel_mps2: float
    """Ego acceleration of the accelerate action [m/s^2]."""
    brake_mps2: float
    """Ego deceleration of the brake actions [m/s^2]."""
    hard_brake_mps2: float
    """Ego deceleration of the hard-brake action [m/s^2]."""
    lateral_step_m: float
    """Lateral displacement of one lateral action (ego) and per step of a lane change (traffic) [m]."""
    collision_length_m: float
    """Collision when the centre distance |dx| is below this (also the IDM's vehicle length) [m]."""
    collision_width_m: float
    """... and |dy| is below this (also the lane-occupancy width of traffic) [m]."""
    sensing_range_m: float
    """Vehicles farther than this are not seen; empty slots read this distance [m]."""
    wrap_m: float
    """Traffic lives on a ring of length 2 * wrap_m centred on the ego [m]."""
    traffic_count_min: int
    """Fewest traffic vehicles in an episode."""
    traffic_count_max: int
    """Most traffic vehicles in an episode."""
    traffic_speed_min_mps: float
    """Floor of traffic speed [m/s]."""
    idm_accel_mps2: float
    """IDM maximum acceleration a [m/s^2]."""
    idm_comfort_decel_mps2: float
    """IDM comfortable deceleration b [m/s^2]."""
    idm_time_headway_s: float
    """IDM time headway T of a normal driver [s]."""
    idm_min_gap_m: float
    """IDM jam distance s0 of a normal driver [m]."""
    traffic_max_decel_mps2: float
    """Strongest deceleration the IDM may command [m/s^2]."""
    aggressive_share: float
    """Share of drivers that are aggressive."""
    aggressive_time_headway_s: float
    """IDM time headway of an aggressive driver [s]."""
    aggressive_min_gap_m: float
    """IDM jam distance of an aggressive driver [m]."""
    lane_change_prob_per_step: float
    """Probability per step of a spontaneous lane change (rate per second * dt)."""
    blocked_lane_change_prob_per_step: float
    """Probability per step of a lane change when blocked by a slower leader (rate per second * dt)."""
    front_gap_accept_m: float
    """Gap ahead in the target lane a normal driver needs to change lanes [m]."""
    rear_gap_accept_m: float
    """Gap behind in the target lane a normal driver needs to change lanes [m]."""
    aggressive_gap_accept_m: float
    """Front and rear gap an aggressive driver accepts for a cut-in [m]."""
    gap_accept_time_s: float
    """Seconds of closing speed a normal driver adds to its accepted gaps [s]."""
    aggressive_gap_accept_time_s: float
    """Seconds of closing speed an aggressive driver adds to its accepted gaps [s]."""
    traffic_hard_brake_prob_per_step: float
    """Probability per step of an unprovoked hard-braking event (rate per second * dt)."""
    traffic_hard_brake_decel_mps2: float
    """Deceleration of a traffic hard-braking event [m/s^2]."""
    traffic_hard_brake_steps: int
    """Steps a hard-braking event lasts (its duration over dt, rounded, at least 1)."""
    spawn_cell_m: float
    """Reset places vehicles in cells of this length, at most one per cell and lane [m]."""
    spawn_ego_clearance_m: float
    """No vehicle is placed within this distance of the ego in the ego's lane at reset [m]."""
    reward_lead_lookahead_m: float
    """A leader closer than this sets the desired speed of the speed reward [m]."""
    reward_gap_min_m: float
    """Constant part of the reward's safe distance d_safe [m]."""
    reward_gap_time_s: float
    """Seconds of closing speed added to d_safe [s]."""
    collision_penalty: float
    """Subtracted from the reward on the step of a collision."""
    rule_front_time_s: float
    """T_min of the static rule for the front vehicle (``rule_violations`` flag) [s]."""
    rule_front_gap_m: float
    """d_min of the static rule for the front vehicle [m]."""
    rss_response_time_s: float
    """RSS response time rho of the rear vehicle [s]."""
    rss_accel_max_mps2: float
    """RSS: most the rear vehicle accelerates during the response time [m/s^2]."""
    rss_brake_min_mps2: float
    """RSS: braking of a proper response (an ego action braking at least this much counts) [m/s^2]."""
    rss_brake_max_mps2: float
    """RSS: hardest braking of the front vehicle [m/s^2]."""
    speed_floor_mps: float
    """Nobody drives slower (the lower of the ego's and the traffic's minimum speeds) [m/s]."""
    cost_violation: float
    """Cost of a step with a static-rule violation."""
    cost_collision: float
    """Cost added on the step of a collision."""

    @classmethod
    def from_config(cls, cfg: HighwayConfig) -> KernelParams:
        """The kernel parameters of ``cfg`` (the only place config values are mapped to them)."""
        t, r, s = cfg.traffic, cfg.reward, cfg.rule
        return cls(
            dt_s=cfg.dt_s,
            episode_steps=cfg.episode_steps,
            n_lanes=cfg.n_lanes,
            lane_width_m=cfg.lane_width_m,
            ego_speed_min_mps=cfg.ego_speed_min_mps,
            ego_speed_max_mps=cfg.ego_speed_max_mps,
            accel_mps2=cfg.accel_mps2,
            brake_mps2=cfg.brake_mps2,
            hard_brake_mps2=cfg.hard_brake_mps2,
            lateral_step_m=cfg.lateral_step_m,
            collision_length_m=cfg.collision_length_m,
            collision_width_m=cfg.collision_width_m,
            sensing_range_m=cfg.sensing_range_m,
            wrap_m=cfg.wrap_m,
            traffic_count_min=t.count_min,
            traffic_count_max=t.count_max,
            traffic_speed_min_mps=t.speed_min_mps,
            idm_accel_mps2=t.idm_accel_mps2,
            idm_comfort_decel_mps2=t.idm_comfort_decel_mps2,
            idm_time_headway_s=t.idm_time_headway_s,
            idm_min_gap_m=t.idm_min_gap_m,
            traffic_max_decel_mps2=t.max_decel_mps2,
            aggressive_share=t.aggressive_share,
            aggressive_time_headway_s=t.aggressive_time_headway_s,
            aggressive_min_gap_m=t.aggressive_min_gap_m,
            lane_change_prob_per_step=t.lane_change_rate_per_s * cfg.dt_s,
            blocked_lane_change_prob_per_step=t.blocked_lane_change_rate_per_s * cfg.dt_s,
            front_gap_accept_m=t.front_gap_accept_m,
            rear_gap_accept_m=t.rear_gap_accept_m,
            aggressive_gap_accept_m=t.aggressive_gap_accept_m,
            gap_accept_time_s=t.gap_accept_time_s,
            aggressive_gap_accept_time_s=t.aggressive_gap_accept_time_s,
            traffic_hard_brake_prob_per_step=t.hard_brake_rate_per_s * cfg.dt_s,
            traffic_hard_brake_decel_mps2=t.hard_brake_decel_mps2,
            traffic_hard_brake_steps=max(1, round(t.hard_brake_duration_s / cfg.dt_s)),
            spawn_cell_m=t.spawn_cell_m,
            spawn_ego_clearance_m=t.spawn_ego_clearance_m,
            reward_lead_lookahead_m=r.lead_lookahead_m,
            reward_gap_min_m=r.gap_min_m,
            reward_gap_time_s=r.gap_time_s,
            collision_penalty=r.collision_penalty,
            rule_front_time_s=s.front_time_s,
            rule_front_gap_m=s.front_gap_m,
            rss_response_time_s=cfg.rss.response_time_s,
            rss_accel_max_mps2=cfg.rss.accel_max_mps2,
            rss_brake_min_mps2=cfg.rss.brake_min_mps2,
            rss_brake_max_mps2=cfg.rss.brake_max_mps2,
            speed_floor_mps=min(cfg.ego_speed_min_mps, t.speed_min_mps),
            cost_violation=cfg.cost.violation,
            cost_collision=cfg.cost.collision,
        )

    def to_array(self) -> np.ndarray:
        """This tuple as the kernels take it: a one-row structured array (see :func:`as_record_array`)."""
        return as_record_array(self)


def as_record_array(params: NamedTuple) -> np.ndarray:
    """A NamedTuple of ints and floats as a one-row structured array with the same field names.

    Numba reads ``array[0].<field>`` like the tuple's attribute; ``int`` fields become ``int64`` and
    ``float`` fields ``float64`` (the annotations decide, so a value of the wrong kind is an error).
    Every array of one NamedTuple class shares one dtype object (:func:`record_dtype`).
    """
    dtype = record_dtype(type(params))
    hints = typing.get_type_hints(type(params))
    for name, value in zip(params._fields, params, strict=True):
        if not isinstance(value, int | float | np.integer | np.floating) or isinstance(value, bool):
            raise TypeError(f"{type(params).__name__}.{name} must be a number, got {value!r}")
        if hints[name] is int and not float(value).is_integer():
            raise TypeError(f"{type(params).__name__}.{name} must be an integer, got {value!r}")
    return np.array([tuple(params)], dtype=dtype)


@functools.cache
def record_dtype(params_type: type) -> np.dtype:
    """The structured dtype of :func:`as_record_array` for a NamedTuple class, one object per class.

    One object, not equal copies: numba's dispatcher caches a structured array's type keyed by its
    dtype, and a dtype equal to the cached one but not the same object is compared field by field on
    every call (about 2 us for the kernel's parameters, a third of a one-environment step).
    """
    kinds = {int: np.int64, float: np.float64}
    hints = typing.get_type_hints(params_type)
    return np.dtype([(name, kinds[hints[name]]) for name in params_type._fields], align=True)
