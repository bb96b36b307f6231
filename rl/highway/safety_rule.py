"""The static safety rule of the paper's eq. (static) and time to collision, as pure vectorized functions.

The rule ``d - T_min * v_close > d_min`` is checked on the 20-dimensional physical state: for the front
vehicle in the ego lane (``v_close = v_ego - v_front = -dv``) and, for a lateral action, for the front
and rear vehicles of the target lane (rear: ``d = -dx``, ``v_close = v_rear - v_ego = dv``). An empty
slot (the sentinel at the sensing range) is safe. Margins are in metres; a margin <= 0 violates.

>>> import numpy as np
>>> float(front_margin(np.float64(30.0), np.float64(-2.0), 3.0, 15.0))
9.0
"""

from __future__ import annotations

import numpy as np

from safelane.core.definitions import LATERAL_DIRECTION, LONGITUDINAL_KIND, Action
from safelane.rl.highway.config import HighwayConfig, SafetyRuleConfig

_DX, _DV, _DY = slice(2, None, 3), slice(3, None, 3), slice(4, None, 3)
"""Columns of dx, dv and dy of the six slots FL FC FR RL RC RR."""
_FL, _FC, _FR, _RL, _RC, _RR = range(6)
_LATERAL = np.asarray(LATERAL_DIRECTION)
_LONGITUDINAL = np.asarray(LONGITUDINAL_KIND)


def front_margin(dx_m, dv_mps, time_s, gap_m):
    """Rule margin to a vehicle ahead: ``dx - T * (v_ego - v_front) - d_min``."""
    return dx_m + time_s * dv_mps - gap_m


def rear_margin(dx_m, dv_mps, time_s, gap_m):
    """Rule margin to a vehicle behind: ``-dx - T * (v_rear - v_ego) - d_min``."""
    return -dx_m - time_s * dv_mps - gap_m


def slot_margins(states: np.ndarray, cfg: HighwayConfig) -> np.ndarray:
    """Rule margin of every slot ``(..., 6)`` (front rule for FL FC FR, rear rule for RL RC RR).

    An empty slot (the sentinel at the sensing range) has margin +inf.
    """
    rule = cfg.rule
    dx, dv = states[..., _DX], states[..., _DV]
    front = front_margin(dx[..., :3], dv[..., :3], rule.front_time_s, rule.front_gap_m)
    rear = rear_margin(dx[..., 3:], dv[..., 3:], rule.rear_time_s, rule.rear_gap_m)
    margins = np.concatenate([front, rear], axis=-1)
    return np.where(np.abs(dx) < cfg.sensing_range_m, margins, np.inf)


def static_margin(states: np.ndarray, cfg: HighwayConfig) -> np.ndarray:
    """Margin of the static check after acting: the front vehicle in the ego lane."""
    rule = cfg.rule
    dx, dv = states[..., 2 + 3 * _FC], states[..., 3 + 3 * _FC]
    return np.where(dx < cfg.sensing_range_m,
                    front_margin(dx, dv, rule.front_time_s, rule.front_gap_m), np.inf)


def static_violation(states: np.ndarray, cfg: HighwayConfig) -> np.ndarray:
    """True where the static rule fails in ``states`` (shape ``(..., 20)``)."""
    return static_margin(states, cfg) <= 0.0


def action_margin(states: np.ndarray, actions: np.ndarray, cfg: HighwayConfig) -> np.ndarray:
    """Rule margin relevant to each action: ego-lane front, plus target-lane front and rear.

    ``states`` must be the state in which the action's outcome is judged (for the handcrafted module,
    the one-step prediction with constant-speed traffic).
    """
    m = slot_margins(states, cfg)
    lateral = _LATERAL[actions]
    left = np.minimum(m[..., _FL], m[..., _RL])
    right = np.minimum(m[..., _FR], m[..., _RR])
    target = np.where(lateral == 1, left, np.where(lateral == -1, right, np.inf))
    return np.minimum(m[..., _FC], target)


def time_to_collision(dx_m: np.ndarray, dv_mps: np.ndarray, length_m: float) -> np.ndarray:
    """Seconds until a vehicle ahead is hit at constant speeds; +inf when not closing.

    The collision happens when the centre distance ``dx`` falls below the collision length, so the
    time is ``(dx - length) / closing speed`` (0 when already overlapping).

    >>> float(time_to_collision(np.array(38.0), np.array(-5.0), 8.0))
    6.0
    """
    closing = -np.asarray(dv_mps, dtype=np.float64)
    gap = np.maximum(np.asarray(dx_m, dtype=np.float64) - length_m, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(closing > 0, gap / closing, np.inf)


def front_ttc(states: np.ndarray, cfg: HighwayConfig) -> np.ndarray:
    """Time to collision with the front vehicle in the ego lane (+inf for an empty slot)."""
    dx, dv = states[..., 2 + 3 * _FC], states[..., 3 + 3 * _FC]
    return np.where(dx < cfg.sensing_range_m, time_to_collision(dx, dv, cfg.collision_length_m),
                    np.inf)


def safe_action_by_ttc(ttc_s: np.ndarray, rule: SafetyRuleConfig) -> np.ndarray:
    """Seed eq. (a_safe): hard brake if T_c <= T_hb, brake if T_hb < T_c <= T_b, else maintain.

    >>> safe_action_by_ttc(np.array([1.0, 2.0, 3.0, 4.0, 5.0]), SafetyRuleConfig()).tolist()
    [3, 3, 2, 2, 0]
    """
    ttc = np.asarray(ttc_s)
    return np.where(
        ttc <= rule.hard_brake_ttc_s,
        int(Action.HARD_BRAKE),
        np.where(ttc <= rule.brake_ttc_s, int(Action.BRAKE), int(Action.MAINTAIN)),
    ).astype(np.int64)


def predict_constant_speed(states: np.ndarray, actions: np.ndarray, cfg: HighwayConfig) -> np.ndarray:
    """One-step outcome of ``actions`` with traffic at constant speed (the handcrafted check's model).

    Positions advance with the current speeds (the paper's eqs. 5-7: x(t+1) = x + v dt), the ego speed takes
    the action's acceleration, and a lateral action shifts every slot's dy by the lateral step.
    Empty slots keep their sentinel distance; their dv follows the new ego speed like a real one.
    """
    out = np.array(states, dtype=np.float64, copy=True)
    accel = np.asarray(_accel_table(cfg))[_LONGITUDINAL[actions]]
    y, v = out[..., 0], out[..., 1]
    y_new = np.clip(y + _LATERAL[actions] * cfg.lateral_step_m, 0.0, cfg.road_max_y_m)
    v_new = np.clip(v + accel * cfg.dt_s, cfg.ego_speed_min_mps, cfg.ego_speed_max_mps)
    dx, dv = out[..., _DX], out[..., _DV]
    occupied = np.abs(dx) < cfg.sensing_range_m
    out[..., _DX] = dx + occupied * dv * cfg.dt_s
    out[..., _DV] = dv + (v - v_new)[..., None]
    out[..., _DY] -= (y_new - y)[..., None]
    out[..., 0] = y_new
    out[..., 1] = v_new
    return out


def _accel_table(cfg: HighwayConfig) -> tuple[float, float, float, float]:
    return (0.0, cfg.accel_mps2, -cfg.brake_mps2, -cfg.hard_brake_mps2)
