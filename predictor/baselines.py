"""Physics baselines every learned predictor is compared with, at every horizon step.

- persistence: the future equals the present, ``s_{t+j} = s_t``;
- constant relative velocity: every occupied slot keeps its relative speed, so
  ``dx_{t+j} = dx_t + j * dt * dv_t`` while ``dv``, ``dy`` and the ego stay as they are; empty
  slots keep their sentinel;
- IDM (:func:`idm`): the visible traffic rolled forward with the simulator's own car-following
  model, the ego by its executed action.

>>> import numpy as np
>>> s = np.r_[3.6, 27.0, [30.0, -2.0, 0.0] + [120.0, 5.0, 0.0] * 5][None, None]
>>> constant_velocity(s, horizon=2, dt_s=1.0)[0, :, 2].tolist()
[28.0, 26.0]
"""

from __future__ import annotations

import numpy as np

from safelane.core.definitions import LATERAL_DIRECTION, LONGITUDINAL_KIND
from safelane.rl.highway.config import HighwayConfig

from .features import DV_COLUMNS, DX_COLUMNS, DY_COLUMNS, presence


def persistence(states: np.ndarray, horizon: int) -> np.ndarray:
    """``(n, k, 20)``: the last history state repeated ``horizon`` times."""
    last = np.asarray(states)[:, -1:, :]
    return np.repeat(last, horizon, axis=1)


def constant_velocity(states: np.ndarray, horizon: int, dt_s: float,
                      sensing_range_m: float = 120.0) -> np.ndarray:
    """``(n, k, 20)``: occupied slots move with their current relative speed."""
    out = persistence(states, horizon).astype(np.float64)
    last = np.asarray(states)[:, -1, :]
    occupied = presence(last, sensing_range_m)                       # (n, 6)
    steps = np.arange(1, horizon + 1)[None, :, None] * dt_s          # (1, k, 1)
    dv = last[:, list(DV_COLUMNS)][:, None, :]                       # (n, 1, 6)
    moved = out[:, :, list(DX_COLUMNS)] + steps * dv
    out[:, :, list(DX_COLUMNS)] = np.where(occupied[:, None, :], moved, out[:, :, list(DX_COLUMNS)])
    return out.astype(np.float32)


REAR_LEADER = {3: 0, 4: None, 5: 2}
"""Visible leader of each rear slot (RL -> FL, RC -> the ego, RR -> FR); front slots drive free."""


def idm(states: np.ndarray, actions: np.ndarray, horizon: int, cfg: HighwayConfig) -> np.ndarray:
    """``(n, k, 20)``: traffic rolled forward with the simulator's IDM, the ego by its executed action.

    The ego takes the window's last executed action for step 1 (acceleration and lateral step as the
    simulator applies them), then keeps its speed and lane. Every visible vehicle follows the IDM of
    a normal driver (the simulator's parameters; driver types, hard-brake events and lane changes are
    not visible) with its leader among the visible ones: a rear slot follows the front slot of its
    lane, the ego lane's rear vehicle the ego; front slots drive on a free road. A vehicle's desired
    speed is not visible either: its current speed is taken (free traffic cruises at its own), so
    only a close leader changes a speed. Positions move with the speeds at the start of each step, as
    the simulator does, so step 1 of ``dx`` equals constant velocity; slots keep their vehicles.
    """
    last = np.asarray(states, np.float64)[:, -1, :]
    action = np.asarray(actions)[:, -1].clip(0, len(LONGITUDINAL_KIND) - 1)
    t, h = cfg.traffic, cfg
    occupied = presence(last, cfg.sensing_range_m)
    dx, ego_v = last[:, list(DX_COLUMNS)].copy(), last[:, 1].copy()
    v = ego_v[:, None] + last[:, list(DV_COLUMNS)]
    v0 = np.maximum(v, t.speed_min_mps)  # desired speeds are not visible: a vehicle cruises at its own
    ego_y = last[:, 0].copy()
    out = np.repeat(last[:, None, :], horizon, axis=1)
    for j in range(horizon):
        kind = np.asarray(LONGITUDINAL_KIND)[action] if j == 0 else np.zeros(len(last), int)
        ego_acc = np.select([kind == 1, kind == 2, kind == 3], [h.accel_mps2, -h.brake_mps2,
                                                                 -h.hard_brake_mps2], 0.0)
        acc = _idm_acceleration(dx, v, v0, ego_v, occupied, t, h.collision_length_m)
        dx = np.where(occupied, dx + (v - ego_v[:, None]) * h.dt_s, dx)
        v = np.clip(v + acc * h.dt_s, t.speed_min_mps, v0)
        ego_v = np.clip(ego_v + ego_acc * h.dt_s, h.ego_speed_min_mps, h.ego_speed_max_mps)
        if j == 0:
            lateral = np.asarray(LATERAL_DIRECTION)[action] * h.lateral_step_m
            moved = np.round((ego_y + lateral) / h.lateral_step_m) * h.lateral_step_m
            new_y = np.clip(moved, 0.0, (h.n_lanes - 1) * h.lane_width_m)
            out[:, :, list(DY_COLUMNS)] -= np.where(occupied, (new_y - ego_y)[:, None], 0.0)[:, None, :]
            ego_y = new_y
        out[:, j, 0], out[:, j, 1] = ego_y, ego_v
        out[:, j, list(DX_COLUMNS)] = dx
        out[:, j, list(DV_COLUMNS)] = np.where(occupied, v - ego_v[:, None], out[:, j, list(DV_COLUMNS)])
    return out.astype(np.float32)


def _idm_acceleration(dx, v, v0, ego_v, occupied, t, length_m):
    """IDM acceleration ``(n, 6)`` of every slot's vehicle with its visible leader (normal driver)."""
    gap = np.full(dx.shape, np.inf)
    v_lead = np.zeros(dx.shape)
    for rear, front in REAR_LEADER.items():
        if front is None:
            gap[:, rear], v_lead[:, rear] = -dx[:, rear], ego_v
        else:
            has = occupied[:, front]
            gap[:, rear] = np.where(has, dx[:, front] - dx[:, rear], np.inf)
            v_lead[:, rear] = np.where(has, v[:, front], 0.0)
    free = 1.0 - (v / v0) ** 4
    s = np.maximum(gap - length_m, 0.1)
    s_star = t.idm_min_gap_m + np.maximum(0.0, v * t.idm_time_headway_s + v * (v - v_lead)
                                          / (2.0 * np.sqrt(t.idm_accel_mps2 * t.idm_comfort_decel_mps2)))
    with np.errstate(invalid="ignore", divide="ignore"):
        acc = np.where(np.isfinite(gap), t.idm_accel_mps2 * (free - (s_star / s) ** 2),
                       t.idm_accel_mps2 * free)
    return np.clip(acc, -t.max_decel_mps2, t.idm_accel_mps2)
