"""Numba kernels of the batched highway: reset and step of ``num_envs`` environments on arrays.

Layout (struct of arrays, one row per environment ``b``):

- ``ego[b] = (y, v)``: lateral position and speed of the ego [m, m/s]; the ego sits at x = 0.
- ``veh[b, i, :]``: traffic vehicle ``i`` (columns ``V_*``): position relative to the ego, lateral
  position, speed, desired speed, target lateral position (lane change), remaining hard-brake steps,
  aggressive flag, and two scratch columns for the simultaneous update.
- ``n_traffic[b]``: active vehicles (rows ``i < n_traffic[b]``), ``t[b]``: steps taken this episode.
- ``rng[b]``: per-environment splitmix64 state, so results do not depend on threads or batch size.

Traffic lives on a ring of length ``2 * wrap`` centred on the ego; the sensing range is at most half
of ``wrap``, so a vehicle is never seen jumping across the seam. Per step the kernel (1) decides every
traffic vehicle's acceleration and lane change from the current state, (2) advances positions with the
current speeds and then speeds with the accelerations (seed eqs. 5-7), (3) checks collisions, builds the
20 affordance indicators and the reward terms, and (4) autoresets finished environments. The agent's
normalized observation is the affine map of :func:`safelane.rl.highway.observation.observation_affine`.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from safelane.core.definitions import LATERAL_DIRECTION, LONGITUDINAL_KIND, STATE_DIM
from safelane.rl.highway import reward as _rw
from safelane.rl.highway import safety_rule as _rule
from safelane.rl.highway.config import SPAWN_EDGE_GAP_M, HighwayConfig
from safelane.rl.highway.rng import uniform as _uniform

# --- parameter vector indices (module globals are compile-time constants for numba) -------------
(P_DT, P_STEPS, P_LANES, P_LANE_W, P_VMIN, P_VMAX, P_ACC, P_BRK, P_HBRK, P_LAT, P_COL_L, P_COL_W,
 P_SENSE, P_WRAP, T_NMIN, T_NMAX, T_VFLOOR, T_IDM_A, T_IDM_B, T_IDM_T, T_IDM_S0, T_MAXDEC,
 T_AGG_SHARE, T_AGG_T, T_AGG_S0, T_LC_RATE, T_LC_BLOCKED, T_FRONT_ACC, T_REAR_ACC, T_AGG_ACC,
 T_HB_RATE, T_HB_DEC, T_HB_STEPS, T_CELL, T_CLEAR, R_LOOK, R_GAPMIN, R_GAPTIME, R_COLL,
 S_FRONT_T, S_FRONT_D, T_ACC_T, T_AGG_ACC_T, N_PARAMS) = range(44)

# --- traffic columns ------------------------------------------------------------------------
V_DX, V_Y, V_V, V_VMAX, V_YTGT, V_BRAKE, V_AGG, V_ACC, V_NTGT, N_VCOLS = range(10)

# --- flag columns of the step output ----------------------------------------------------------
F_TERMINATED, F_TRUNCATED, F_COLLISION, F_VIOLATION, F_LANE_CHANGE, N_FLAGS = range(6)
# --- scalar columns: total reward, then the terms of rl.reward.REWARD_TERMS -------------------
O_REWARD, O_SPEED, O_LANE, O_GAP, O_COLLISION, N_SCALARS = range(6)

BLOCKED_LOOKAHEAD_M = 60.0
"""A leader closer than this and slower than the driver's desired speed makes it want to change lanes [m]."""
GEOMETRY_EPS_M = 1e-6
"""Lateral comparisons shrink the width by this much, so positions that are equal on paper but differ
by floating-point rounding (6.3 - 3.6 = 2.6999999999999997) do not count as overlapping [m]."""

# The reward terms and the rule are the pure functions of rl.reward / rl.safety_rule, compiled here.
_speed_reward = nb.njit(inline="always", cache=True)(_rw.speed_reward)
_lane_reward = nb.njit(inline="always", cache=True)(_rw.lane_reward)
_gap_reward = nb.njit(inline="always", cache=True)(_rw.gap_reward)
_safe_distance = nb.njit(inline="always", cache=True)(_rw.safe_distance)
_front_margin = nb.njit(inline="always", cache=True)(_rule.front_margin)

_LONG_KIND = np.asarray(LONGITUDINAL_KIND, dtype=np.int64)
_LAT_DIR = np.asarray(LATERAL_DIRECTION, dtype=np.int64)


def params_from_config(cfg: HighwayConfig) -> tuple[np.ndarray, np.ndarray]:
    """Flatten a config into the kernel's parameter vector and traffic speed choices."""
    t, r, s = cfg.traffic, cfg.reward, cfg.rule
    values = [
        cfg.dt_s, cfg.episode_steps, cfg.n_lanes, cfg.lane_width_m, cfg.ego_speed_min_mps,
        cfg.ego_speed_max_mps, cfg.accel_mps2, cfg.brake_mps2, cfg.hard_brake_mps2,
        cfg.lateral_step_m, cfg.collision_length_m, cfg.collision_width_m, cfg.sensing_range_m,
        cfg.wrap_m, t.count_min, t.count_max, t.speed_min_mps, t.idm_accel_mps2,
        t.idm_comfort_decel_mps2, t.idm_time_headway_s, t.idm_min_gap_m, t.max_decel_mps2,
        t.aggressive_share, t.aggressive_time_headway_s, t.aggressive_min_gap_m,
        t.lane_change_rate_per_s * cfg.dt_s, t.blocked_lane_change_rate_per_s * cfg.dt_s,
        t.front_gap_accept_m, t.rear_gap_accept_m, t.aggressive_gap_accept_m,
        t.hard_brake_rate_per_s * cfg.dt_s, t.hard_brake_decel_mps2,
        max(1.0, round(t.hard_brake_duration_s / cfg.dt_s)), t.spawn_cell_m,
        t.spawn_ego_clearance_m, r.lead_lookahead_m, r.gap_min_m, r.gap_time_s,
        r.collision_penalty, s.front_time_s, s.front_gap_m, t.gap_accept_time_s,
        t.aggressive_gap_accept_time_s,
    ]
    assert len(values) == N_PARAMS
    return np.asarray(values, dtype=np.float64), np.asarray(t.speed_choices_mps, dtype=np.float64)


# --- small geometry helpers -------------------------------------------------------------------
@nb.njit(inline="always", cache=True)
def _lane_of(y, lane_w, n_lanes):
    lane = int(math.floor(y / lane_w + 0.5))
    return min(max(lane, 0), n_lanes - 1)


@nb.njit(inline="always", cache=True)
def _forward(dx_from, dx_to, ring):
    """Distance driving forward on the ring from ``dx_from`` to ``dx_to``, in [0, ring)."""
    d = dx_to - dx_from
    if d < 0.0:
        d += ring
    return d


@nb.njit(inline="always", cache=True)
def _in_lane(y_other, y_lane, ytgt_other, width):
    return abs(y_other - y_lane) < width or abs(ytgt_other - y_lane) < width


# --- reset ------------------------------------------------------------------------------------
@nb.njit(cache=True)
def _reset_one(b, ego, veh, n_traffic, t, rng, p, speeds, cells):
    lane_w = p[P_LANE_W]
    n_lanes = int(p[P_LANES])
    nmin, nmax = int(p[T_NMIN]), int(p[T_NMAX])
    n = nmin + min(int(_uniform(rng, b) * (nmax - nmin + 1)), nmax - nmin)
    ego_lane = min(int(_uniform(rng, b) * n_lanes), n_lanes - 1)
    ego[b, 0] = ego_lane * lane_w
    ego[b, 1] = p[P_VMIN] + _uniform(rng, b) * (p[P_VMAX] - p[P_VMIN])

    cell = p[T_CELL]
    per_lane = int(2.0 * p[P_WRAP] // cell)
    clear = p[T_CLEAR]
    n_valid = 0
    for c in range(n_lanes * per_lane):
        lane = c // per_lane
        start = -p[P_WRAP] + (c % per_lane) * cell
        if lane == ego_lane and start < clear and start + cell > -clear:
            continue
        cells[b, n_valid] = c
        n_valid += 1
    half = 0.5 * p[P_COL_L] + SPAWN_EDGE_GAP_M
    for i in range(n):  # partial Fisher-Yates: n distinct cells
        k = i + min(int(_uniform(rng, b) * (n_valid - i)), n_valid - i - 1)
        c = cells[b, k]
        cells[b, k] = cells[b, i]
        cells[b, i] = c
        lane = c // per_lane
        start = -p[P_WRAP] + (c % per_lane) * cell
        veh[b, i, V_DX] = start + half + _uniform(rng, b) * (cell - 2.0 * half)
        veh[b, i, V_Y] = lane * lane_w
        veh[b, i, V_YTGT] = lane * lane_w
        vmax = speeds[min(int(_uniform(rng, b) * speeds.shape[0]), speeds.shape[0] - 1)]
        veh[b, i, V_VMAX] = vmax
        veh[b, i, V_V] = vmax
        veh[b, i, V_BRAKE] = 0.0
        veh[b, i, V_AGG] = 1.0 if _uniform(rng, b) < p[T_AGG_SHARE] else 0.0
        veh[b, i, V_ACC] = 0.0
        veh[b, i, V_NTGT] = lane * lane_w
    for i in range(n, veh.shape[1]):
        for col in range(N_VCOLS):
            veh[b, i, col] = np.nan
    n_traffic[b] = n
    t[b] = 0


# --- observation ------------------------------------------------------------------------------
@nb.njit(cache=True)
def _observe(b, ego, veh, n_traffic, p, state):
    """Write the 20 physical affordance indicators of environment ``b`` into ``state[b]``."""
    lane_w, n_lanes, sense = p[P_LANE_W], int(p[P_LANES]), p[P_SENSE]
    y_e, v_e = ego[b, 0], ego[b, 1]
    ego_lane = _lane_of(y_e, lane_w, n_lanes)
    state[b, 0] = y_e
    state[b, 1] = v_e
    for s in range(6):  # slots FL FC FR RL RC RR: offset +1, 0, -1; front for s < 3
        offset = 1 - (s % 3)
        base = 2 + 3 * s
        if s < 3:
            state[b, base] = sense
            state[b, base + 1] = p[P_VMAX] - v_e
        else:
            state[b, base] = -sense
            state[b, base + 1] = p[P_VMIN] - v_e
        state[b, base + 2] = (ego_lane + offset) * lane_w - y_e
    for i in range(n_traffic[b]):
        dx = veh[b, i, V_DX]
        if abs(dx) > sense:
            continue
        offset = _lane_of(veh[b, i, V_Y], lane_w, n_lanes) - ego_lane
        if offset < -1 or offset > 1:
            continue
        s = (1 - offset) + (0 if dx >= 0.0 else 3)
        base = 2 + 3 * s
        if abs(dx) < abs(state[b, base]):
            state[b, base] = dx
            state[b, base + 1] = veh[b, i, V_V] - v_e
            state[b, base + 2] = veh[b, i, V_Y] - y_e


@nb.njit(inline="always", cache=True)
def _normalize(b, state, affine, obs):
    """``obs[b] = state[b] * scale + offset`` with ``affine = (scale, offset)`` of rl.observation."""
    for k in range(state.shape[1]):
        obs[b, k] = state[b, k] * affine[0, k] + affine[1, k]


# --- traffic decisions ------------------------------------------------------------------------
@nb.njit(cache=True)
def _leader(b, i, ego, veh, n, p):
    """Ring gap (centre to centre) and speed of the nearest vehicle ahead of ``i`` in its lane(s).

    Only vehicles within half the ring ahead count; beyond that the road is free (+inf).
    """
    ring, width = 2.0 * p[P_WRAP], p[P_COL_W] - GEOMETRY_EPS_M
    dx_i, y_i, ytgt_i = veh[b, i, V_DX], veh[b, i, V_Y], veh[b, i, V_YTGT]
    gap, v_lead = 0.5 * ring, 0.0
    for j in range(n):
        if j == i:
            continue
        y_j = veh[b, j, V_Y]
        if abs(y_j - y_i) < width or abs(y_j - ytgt_i) < width:
            d = _forward(dx_i, veh[b, j, V_DX], ring)
            if d < gap:
                gap, v_lead = d, veh[b, j, V_V]
    y_e = ego[b, 0]
    if abs(y_e - y_i) < width or abs(y_e - ytgt_i) < width:
        d = _forward(dx_i, 0.0, ring)
        if d < gap:
            gap, v_lead = d, ego[b, 1]
    if gap >= 0.5 * ring:
        return np.inf, 0.0
    return gap, v_lead


@nb.njit(cache=True)
def _idm_accel(v, v0, gap, v_lead, aggressive, p):
    a_max, b_comf = p[T_IDM_A], p[T_IDM_B]
    headway = p[T_AGG_T] if aggressive else p[T_IDM_T]
    s0 = p[T_AGG_S0] if aggressive else p[T_IDM_S0]
    free = 1.0 - (v / v0) ** 4
    if gap == np.inf:
        acc = a_max * free
    else:
        s = max(gap - p[P_COL_L], 0.1)
        s_star = s0 + max(0.0, v * headway + v * (v - v_lead) / (2.0 * math.sqrt(a_max * b_comf)))
        acc = a_max * (free - (s_star / s) ** 2)
    return min(max(acc, -p[T_MAXDEC]), a_max)


@nb.njit(cache=True)
def _gap_accepted(b, i, y_lane, ego, veh, n, p, aggressive):
    """Whether ``i`` accepts the gap in the lane at ``y_lane`` (vehicles in it or entering it).

    A gap must exceed a base distance plus ``time`` seconds of closing speed to the vehicle ahead
    (if ``i`` is faster) and from the vehicle behind (if it is faster).
    """
    ring, width = 2.0 * p[P_WRAP], p[P_COL_W] - GEOMETRY_EPS_M
    dx_i, v_i = veh[b, i, V_DX], veh[b, i, V_V]
    base = p[T_AGG_ACC] if aggressive else p[T_FRONT_ACC]
    base_rear = p[T_AGG_ACC] if aggressive else p[T_REAR_ACC]
    time = p[T_AGG_ACC_T] if aggressive else p[T_ACC_T]
    for j in range(n + 1):
        if j == i:
            continue
        if j < n:
            y_j, ytgt_j, dx_j, v_j = veh[b, j, V_Y], veh[b, j, V_YTGT], veh[b, j, V_DX], veh[b, j, V_V]
        else:
            y_j, ytgt_j, dx_j, v_j = ego[b, 0], ego[b, 0], 0.0, ego[b, 1]
        if not _in_lane(y_j, y_lane, ytgt_j, width):
            continue
        d = _forward(dx_i, dx_j, ring)
        if d < 0.5 * ring:
            if d < base + time * max(v_i - v_j, 0.0):
                return False
        elif ring - d < base_rear + time * max(v_j - v_i, 0.0):
            return False
    return True


@nb.njit(cache=True)
def _decide(b, i, ego, veh, n, p, rng):
    """Acceleration and lane-change target of traffic vehicle ``i`` (written to scratch columns)."""
    v, v0 = veh[b, i, V_V], veh[b, i, V_VMAX]
    aggressive = veh[b, i, V_AGG] > 0.5
    gap, v_lead = _leader(b, i, ego, veh, n, p)
    acc = _idm_accel(v, v0, gap, v_lead, aggressive, p)
    braking = veh[b, i, V_BRAKE] > 0.0
    if not braking and _uniform(rng, b) < p[T_HB_RATE]:
        veh[b, i, V_BRAKE] = p[T_HB_STEPS]
        braking = True
    if braking:
        acc = min(acc, -p[T_HB_DEC])
        veh[b, i, V_BRAKE] -= 1.0
    veh[b, i, V_ACC] = acc
    veh[b, i, V_NTGT] = veh[b, i, V_YTGT]

    u_change, u_dir = _uniform(rng, b), _uniform(rng, b)
    n_lanes, lane_w = int(p[P_LANES]), p[P_LANE_W]
    if n_lanes < 2 or braking or veh[b, i, V_YTGT] != veh[b, i, V_Y]:
        return
    blocked = gap < BLOCKED_LOOKAHEAD_M and v_lead < v0 - 1.0
    if u_change >= (p[T_LC_BLOCKED] if blocked else p[T_LC_RATE]):
        return
    lane = _lane_of(veh[b, i, V_Y], lane_w, n_lanes)
    direction = 1 if u_dir < 0.5 else -1
    if lane + direction < 0 or lane + direction >= n_lanes:
        direction = -direction
    target_y = (lane + direction) * lane_w
    if _gap_accepted(b, i, target_y, ego, veh, n, p, aggressive):
        veh[b, i, V_NTGT] = target_y


@nb.njit(cache=True)
def _move_traffic(b, i, ego, veh, p, ring):
    dt = p[P_DT]
    dx = veh[b, i, V_DX] + (veh[b, i, V_V] - ego[b, 1]) * dt
    half = 0.5 * ring
    if dx >= half:
        dx -= ring
    elif dx < -half:
        dx += ring
    veh[b, i, V_DX] = dx
    ytgt = veh[b, i, V_NTGT]
    veh[b, i, V_YTGT] = ytgt
    diff = ytgt - veh[b, i, V_Y]
    if abs(diff) <= p[P_LAT] + 1e-9:
        veh[b, i, V_Y] = ytgt
    else:
        veh[b, i, V_Y] += p[P_LAT] if diff > 0 else -p[P_LAT]
    v_new = veh[b, i, V_V] + veh[b, i, V_ACC] * dt
    veh[b, i, V_V] = min(max(v_new, p[T_VFLOOR]), veh[b, i, V_VMAX])


# --- reward -----------------------------------------------------------------------------------
@nb.njit(cache=True)
def _reward(b, state, collided, p, out):
    y_e, v_e = state[b, 0], state[b, 1]
    d_lead, v_lead = state[b, 5], v_e + state[b, 6]
    if d_lead < p[R_LOOK]:
        v_des = min(max(v_lead, p[P_VMIN]), p[P_VMAX])
    else:
        v_des = p[P_VMAX]
    y_des = _lane_of(y_e, p[P_LANE_W], int(p[P_LANES])) * p[P_LANE_W]
    d_safe = _safe_distance(v_e, v_lead, p[R_GAPMIN], p[R_GAPTIME])
    r_v = _speed_reward(v_e, v_des)
    r_y = _lane_reward(y_e, y_des)
    r_x = _gap_reward(d_lead, d_safe)
    r_c = -p[R_COLL] if collided else 0.0
    out[b, O_SPEED], out[b, O_LANE], out[b, O_GAP], out[b, O_COLLISION] = r_v, r_y, r_x, r_c
    out[b, O_REWARD] = r_v + r_y + r_x + r_c


# --- step -------------------------------------------------------------------------------------
@nb.njit(cache=True)
def _step_one(b, ego, veh, n_traffic, t, rng, actions, p, speeds, cells, affine, state, obs,
              final_state, final_obs, scalars, flags, autoreset):
    n = n_traffic[b]
    ring = 2.0 * p[P_WRAP]
    a = actions[b]
    for i in range(n):
        _decide(b, i, ego, veh, n, p, rng)
    for i in range(n):
        _move_traffic(b, i, ego, veh, p, ring)

    kind = _LONG_KIND[a]
    acc = 0.0
    if kind == 1:
        acc = p[P_ACC]
    elif kind == 2:
        acc = -p[P_BRK]
    elif kind == 3:
        acc = -p[P_HBRK]
    old_lane = _lane_of(ego[b, 0], p[P_LANE_W], int(p[P_LANES]))
    step = p[P_LAT]
    y_new = round((ego[b, 0] + _LAT_DIR[a] * step) / step) * step
    ego[b, 0] = min(max(y_new, 0.0), (p[P_LANES] - 1.0) * p[P_LANE_W])
    ego[b, 1] = min(max(ego[b, 1] + acc * p[P_DT], p[P_VMIN]), p[P_VMAX])

    collided = False
    width = p[P_COL_W] - GEOMETRY_EPS_M
    for i in range(n):
        if abs(veh[b, i, V_DX]) < p[P_COL_L] and abs(veh[b, i, V_Y] - ego[b, 0]) < width:
            collided = True
    _observe(b, ego, veh, n_traffic, p, state)
    _normalize(b, state, affine, obs)
    _reward(b, state, collided, p, scalars)
    t[b] += 1
    fc_dx, fc_dv = state[b, 5], state[b, 6]
    flags[b, F_COLLISION] = collided
    margin = _front_margin(fc_dx, fc_dv, p[S_FRONT_T], p[S_FRONT_D])
    flags[b, F_VIOLATION] = fc_dx < p[P_SENSE] and margin <= 0.0
    flags[b, F_LANE_CHANGE] = _lane_of(ego[b, 0], p[P_LANE_W], int(p[P_LANES])) != old_lane
    flags[b, F_TERMINATED] = collided
    flags[b, F_TRUNCATED] = (not collided) and t[b] >= int(p[P_STEPS])
    if autoreset and (flags[b, F_TERMINATED] or flags[b, F_TRUNCATED]):
        final_state[b, :] = state[b, :]
        final_obs[b, :] = obs[b, :]
        _reset_one(b, ego, veh, n_traffic, t, rng, p, speeds, cells)
        _observe(b, ego, veh, n_traffic, p, state)
        _normalize(b, state, affine, obs)


# Two module-level loops rather than one function jitted twice: numba's cache keys on the function,
# not on the parallel flag, so one source function would share (and clobber) a cache entry.
@nb.njit(cache=True)
def step_serial(ego, veh, n_traffic, t, rng, actions, p, speeds, cells, affine, state, obs,
                final_state, final_obs, scalars, flags, autoreset):
    """Step every environment on one thread (lowest call overhead; used for small batches)."""
    for b in range(ego.shape[0]):
        _step_one(b, ego, veh, n_traffic, t, rng, actions, p, speeds, cells, affine, state, obs,
                  final_state, final_obs, scalars, flags, autoreset)


@nb.njit(cache=True, parallel=True)
def step_parallel(ego, veh, n_traffic, t, rng, actions, p, speeds, cells, affine, state, obs,
                  final_state, final_obs, scalars, flags, autoreset):
    """Step every environment, spreading them over numba's threads."""
    for b in nb.prange(ego.shape[0]):
        _step_one(b, ego, veh, n_traffic, t, rng, actions, p, speeds, cells, affine, state, obs,
                  final_state, final_obs, scalars, flags, autoreset)


@nb.njit(cache=True)
def reset_serial(mask, ego, veh, n_traffic, t, rng, p, speeds, cells, affine, state, obs):
    """Reset the environments selected by ``mask``."""
    for b in range(ego.shape[0]):
        if mask[b]:
            _reset_one(b, ego, veh, n_traffic, t, rng, p, speeds, cells)
            _observe(b, ego, veh, n_traffic, p, state)
            _normalize(b, state, affine, obs)


observe = _observe
"""Rebuild the state of one environment from its arrays (after loading a scene)."""

assert STATE_DIM == 20
