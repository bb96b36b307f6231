"""Numba kernels of the batched highway: reset and step of ``num_envs`` environments on arrays.

Layout (struct of arrays, one row per environment ``b``):

- ``ego[b] = (y, v)``: lateral position and speed of the ego [m, m/s]; the ego sits at x = 0.
- ``veh[b, i, :]``: traffic vehicle ``i`` (columns ``V_*``): position relative to the ego, lateral
  position, speed, desired speed, target lateral position (lane change), remaining hard-brake steps,
  aggressive flag, two scratch columns for the simultaneous update, and its relation to the ego for
  collision attribution (:mod:`safelane.rl.highway.responsibility`): lateral overlap at the end of the
  last step, an RSS danger in progress, its cause, whether the ego caused it, whether the ego failed
  to brake during it.
- ``n_traffic[b]``: active vehicles (rows ``i < n_traffic[b]``), ``t[b]``: steps taken this episode.
- ``rng[b]``: per-environment splitmix64 state, so results do not depend on threads or batch size.
- ``params``: the config values the kernels read, a :class:`KernelParams` built by
  :meth:`KernelParams.from_config` and passed as a one-row structured array; kernels read ``p.<field>``.

Traffic lives on a ring of length ``2 * wrap`` centred on the ego; the sensing range is at most half
of ``wrap``, so a vehicle is never seen jumping across the seam. Per step the kernel (1) decides every
traffic vehicle's acceleration and lane change from the current state, (2) advances positions with the
current speeds and then speeds with the accelerations (the paper's eqs. 5-7), (3) checks collisions,
attributes them (cause and the ego's responsibility), builds the 20 affordance indicators, the reward
terms and the cost, and (4) autoresets finished environments.
The agent's normalized observation is the affine map of
:func:`safelane.rl.highway.observation.observation_affine`.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from safelane.core.definitions import LATERAL_DIRECTION, LONGITUDINAL_KIND, STATE_DIM
from safelane.rl.highway import responsibility as _rss
from safelane.rl.highway import reward as _rw
from safelane.rl.highway import safety_rule as _rule
from safelane.rl.highway.config import SPAWN_EDGE_GAP_M
from safelane.rl.highway.kernel_params import (  # noqa: F401 (the kernels' columns, exported here too)
    BLOCKED_LOOKAHEAD_M,
    F_COLLISION,
    F_LANE_CHANGE,
    F_RESPONSIBLE,
    F_TERMINATED,
    F_TRUNCATED,
    F_VIOLATION,
    GEOMETRY_EPS_M,
    N_FLAGS,
    N_SCALARS,
    N_VCOLS,
    O_COLLISION,
    O_COST,
    O_GAP,
    O_LANE,
    O_REWARD,
    O_SPEED,
    V_ACC,
    V_AGG,
    V_BRAKE,
    V_CAUSE,
    V_DANGER,
    V_DX,
    V_EGO_CAUSED,
    V_NO_RESPONSE,
    V_NTGT,
    V_OVERLAP,
    V_V,
    V_VMAX,
    V_Y,
    V_YTGT,
    KernelParams,
    as_record_array,
    record_dtype,
)
from safelane.rl.highway.rng import uniform as _uniform

# The reward terms and the rule are the pure functions of rl.reward / rl.safety_rule, compiled here.
_speed_reward = nb.njit(inline="always", cache=True)(_rw.speed_reward)
_lane_reward = nb.njit(inline="always", cache=True)(_rw.lane_reward)
_gap_reward = nb.njit(inline="always", cache=True)(_rw.gap_reward)
_safe_distance = nb.njit(inline="always", cache=True)(_rw.safe_distance)
_front_margin = nb.njit(inline="always", cache=True)(_rule.front_margin)
_rss_distance = nb.njit(inline="always", cache=True)(_rss.rss_distance)

_LONG_KIND = np.asarray(LONGITUDINAL_KIND, dtype=np.int64)
_LAT_DIR = np.asarray(LATERAL_DIRECTION, dtype=np.int64)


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
    lane_w = p.lane_width_m
    n_lanes = p.n_lanes
    nmin, nmax = p.traffic_count_min, p.traffic_count_max
    n = nmin + min(int(_uniform(rng, b) * (nmax - nmin + 1)), nmax - nmin)
    ego_lane = min(int(_uniform(rng, b) * n_lanes), n_lanes - 1)
    ego[b, 0] = ego_lane * lane_w
    ego[b, 1] = p.ego_speed_min_mps + _uniform(rng, b) * (p.ego_speed_max_mps - p.ego_speed_min_mps)

    cell = p.spawn_cell_m
    per_lane = int(2.0 * p.wrap_m // cell)
    clear = p.spawn_ego_clearance_m
    n_valid = 0
    for c in range(n_lanes * per_lane):
        lane = c // per_lane
        start = -p.wrap_m + (c % per_lane) * cell
        if lane == ego_lane and start < clear and start + cell > -clear:
            continue
        cells[b, n_valid] = c
        n_valid += 1
    half = 0.5 * p.collision_length_m + SPAWN_EDGE_GAP_M
    for i in range(n):  # partial Fisher-Yates: n distinct cells
        k = i + min(int(_uniform(rng, b) * (n_valid - i)), n_valid - i - 1)
        c = cells[b, k]
        cells[b, k] = cells[b, i]
        cells[b, i] = c
        lane = c // per_lane
        start = -p.wrap_m + (c % per_lane) * cell
        veh[b, i, V_DX] = start + half + _uniform(rng, b) * (cell - 2.0 * half)
        veh[b, i, V_Y] = lane * lane_w
        veh[b, i, V_YTGT] = lane * lane_w
        vmax = speeds[min(int(_uniform(rng, b) * speeds.shape[0]), speeds.shape[0] - 1)]
        veh[b, i, V_VMAX] = vmax
        veh[b, i, V_V] = vmax
        veh[b, i, V_BRAKE] = 0.0
        veh[b, i, V_AGG] = 1.0 if _uniform(rng, b) < p.aggressive_share else 0.0
        veh[b, i, V_ACC] = 0.0
        veh[b, i, V_NTGT] = lane * lane_w
    for i in range(n, veh.shape[1]):
        for col in range(N_VCOLS):
            veh[b, i, col] = np.nan
    n_traffic[b] = n
    t[b] = 0
    _start_tracking(b, ego, veh, n, p)


# --- collision attribution (rl.highway.responsibility) ---------------------------------------
@nb.njit(inline="always", cache=True)
def _overlaps(b, i, ego, veh, p):
    """Vehicle ``i``'s body overlaps the ego's laterally (the lateral half of the collision test)."""
    return abs(veh[b, i, V_Y] - ego[b, 0]) < p.collision_width_m - GEOMETRY_EPS_M


@nb.njit(cache=True)
def _track(b, i, ego, veh, p, ego_moved, ego_braked, at_start):
    """Update vehicle ``i``'s danger with the ego after a step (or at the start of an episode).

    A danger holds while the bodies overlap laterally and the gap is below the RSS safe distance of
    whichever is behind. Its cause and whether the ego caused it are fixed when it begins; the ego
    failing to brake while it is behind in a danger that held before this step is recorded too.
    """
    dx = veh[b, i, V_DX]
    ego_behind = dx >= 0.0
    if veh[b, i, V_DANGER] > 0.5 and ego_behind and not ego_braked:
        veh[b, i, V_NO_RESPONSE] = 1.0
    overlap = _overlaps(b, i, ego, veh, p)
    unsafe = False
    if overlap:
        v_e, v_i = ego[b, 1], veh[b, i, V_V]
        v_rear, v_front = (v_e, v_i) if ego_behind else (v_i, v_e)
        safe = _rss_distance(v_rear, v_front, p.rss_response_time_s, p.rss_accel_max_mps2,
                             p.rss_brake_min_mps2, p.rss_brake_max_mps2, p.speed_floor_mps)
        unsafe = abs(dx) - p.collision_length_m < safe
    if not unsafe:
        veh[b, i, V_DANGER] = 0.0
        veh[b, i, V_CAUSE] = 0.0
        veh[b, i, V_EGO_CAUSED] = 0.0
        veh[b, i, V_NO_RESPONSE] = 0.0
    elif veh[b, i, V_DANGER] < 0.5:
        if veh[b, i, V_OVERLAP] < 0.5 and not at_start:  # a lateral move created the overlap
            cause = _rss.CAUSE_EGO_LANE_CHANGE if ego_moved else _rss.CAUSE_CUT_IN
            ego_caused = ego_moved
        else:  # the gap closed (or the episode started this way: nobody's doing)
            cause = _rss.CAUSE_EGO_REAR_END if ego_behind else _rss.CAUSE_REAR_ENDED
            ego_caused = ego_behind and not at_start
        veh[b, i, V_DANGER] = 1.0
        veh[b, i, V_CAUSE] = cause
        veh[b, i, V_EGO_CAUSED] = 1.0 if ego_caused else 0.0
        veh[b, i, V_NO_RESPONSE] = 0.0
    veh[b, i, V_OVERLAP] = 1.0 if overlap else 0.0


@nb.njit(cache=True)
def _start_tracking(b, ego, veh, n, p):
    """Begin attribution for an episode: no history, dangers that exist now are nobody's doing.

    With no danger in progress, :func:`_track` writes every attribution column of the vehicle.
    """
    for i in range(n):
        veh[b, i, V_DANGER] = 0.0
        _track(b, i, ego, veh, p, False, True, True)


# --- observation ------------------------------------------------------------------------------
@nb.njit(cache=True)
def _observe(b, ego, veh, n_traffic, p, state):
    """Write the 20 physical affordance indicators of environment ``b`` into ``state[b]``."""
    lane_w, n_lanes, sense = p.lane_width_m, p.n_lanes, p.sensing_range_m
    y_e, v_e = ego[b, 0], ego[b, 1]
    ego_lane = _lane_of(y_e, lane_w, n_lanes)
    state[b, 0] = y_e
    state[b, 1] = v_e
    for s in range(6):  # slots FL FC FR RL RC RR: offset +1, 0, -1; front for s < 3
        offset = 1 - (s % 3)
        base = 2 + 3 * s
        if s < 3:
            state[b, base] = sense
            state[b, base + 1] = p.ego_speed_max_mps - v_e
        else:
            state[b, base] = -sense
            state[b, base + 1] = p.ego_speed_min_mps - v_e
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
    ring, width = 2.0 * p.wrap_m, p.collision_width_m - GEOMETRY_EPS_M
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
    a_max, b_comf = p.idm_accel_mps2, p.idm_comfort_decel_mps2
    headway = p.aggressive_time_headway_s if aggressive else p.idm_time_headway_s
    s0 = p.aggressive_min_gap_m if aggressive else p.idm_min_gap_m
    free = 1.0 - (v / v0) ** 4
    if gap == np.inf:
        acc = a_max * free
    else:
        s = max(gap - p.collision_length_m, 0.1)
        s_star = s0 + max(0.0, v * headway + v * (v - v_lead) / (2.0 * math.sqrt(a_max * b_comf)))
        acc = a_max * (free - (s_star / s) ** 2)
    return min(max(acc, -p.traffic_max_decel_mps2), a_max)


@nb.njit(cache=True)
def _gap_accepted(b, i, y_lane, ego, veh, n, p, aggressive):
    """Whether ``i`` accepts the gap in the lane at ``y_lane`` (vehicles in it or entering it).

    A gap must exceed a base distance plus ``time`` seconds of closing speed to the vehicle ahead
    (if ``i`` is faster) and from the vehicle behind (if it is faster).
    """
    ring, width = 2.0 * p.wrap_m, p.collision_width_m - GEOMETRY_EPS_M
    dx_i, v_i = veh[b, i, V_DX], veh[b, i, V_V]
    base = p.aggressive_gap_accept_m if aggressive else p.front_gap_accept_m
    base_rear = p.aggressive_gap_accept_m if aggressive else p.rear_gap_accept_m
    time = p.aggressive_gap_accept_time_s if aggressive else p.gap_accept_time_s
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
    if not braking and _uniform(rng, b) < p.traffic_hard_brake_prob_per_step:
        veh[b, i, V_BRAKE] = p.traffic_hard_brake_steps
        braking = True
    if braking:
        acc = min(acc, -p.traffic_hard_brake_decel_mps2)
        veh[b, i, V_BRAKE] -= 1.0
    veh[b, i, V_ACC] = acc
    veh[b, i, V_NTGT] = veh[b, i, V_YTGT]

    u_change, u_dir = _uniform(rng, b), _uniform(rng, b)
    n_lanes, lane_w = p.n_lanes, p.lane_width_m
    if n_lanes < 2 or braking or veh[b, i, V_YTGT] != veh[b, i, V_Y]:
        return
    blocked = gap < BLOCKED_LOOKAHEAD_M and v_lead < v0 - 1.0
    if u_change >= (p.blocked_lane_change_prob_per_step if blocked else p.lane_change_prob_per_step):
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
    dt = p.dt_s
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
    if abs(diff) <= p.lateral_step_m + 1e-9:
        veh[b, i, V_Y] = ytgt
    else:
        veh[b, i, V_Y] += p.lateral_step_m if diff > 0 else -p.lateral_step_m
    v_new = veh[b, i, V_V] + veh[b, i, V_ACC] * dt
    veh[b, i, V_V] = min(max(v_new, p.traffic_speed_min_mps), veh[b, i, V_VMAX])


# --- reward -----------------------------------------------------------------------------------
@nb.njit(cache=True)
def _reward(b, state, collided, violation, p, out):
    y_e, v_e = state[b, 0], state[b, 1]
    d_lead, v_lead = state[b, 5], v_e + state[b, 6]
    if d_lead < p.reward_lead_lookahead_m:
        v_des = min(max(v_lead, p.ego_speed_min_mps), p.ego_speed_max_mps)
    else:
        v_des = p.ego_speed_max_mps
    y_des = _lane_of(y_e, p.lane_width_m, p.n_lanes) * p.lane_width_m
    d_safe = _safe_distance(v_e, v_lead, p.reward_gap_min_m, p.reward_gap_time_s)
    r_v = _speed_reward(v_e, v_des)
    r_y = _lane_reward(y_e, y_des)
    r_x = _gap_reward(d_lead, d_safe)
    r_c = -p.collision_penalty if collided else 0.0
    out[b, O_SPEED], out[b, O_LANE], out[b, O_GAP], out[b, O_COLLISION] = r_v, r_y, r_x, r_c
    out[b, O_REWARD] = r_v + r_y + r_x + r_c
    out[b, O_COST] = (p.cost_violation if violation else 0.0) + (p.cost_collision if collided else 0.0)


# --- step -------------------------------------------------------------------------------------
@nb.njit(cache=True)
def _step_one(b, ego, veh, n_traffic, t, rng, actions, params, speeds, cells, affine, state, obs,
              final_state, final_obs, scalars, flags, causes, autoreset):
    p = params[0]  # read per environment: a record captured by a prange loop does not lower
    n = n_traffic[b]
    ring = 2.0 * p.wrap_m
    a = actions[b]
    for i in range(n):
        _decide(b, i, ego, veh, n, p, rng)
    for i in range(n):
        _move_traffic(b, i, ego, veh, p, ring)

    kind = _LONG_KIND[a]
    acc = 0.0
    if kind == 1:
        acc = p.accel_mps2
    elif kind == 2:
        acc = -p.brake_mps2
    elif kind == 3:
        acc = -p.hard_brake_mps2
    old_lane = _lane_of(ego[b, 0], p.lane_width_m, p.n_lanes)
    step = p.lateral_step_m
    y_old = ego[b, 0]
    y_new = round((y_old + _LAT_DIR[a] * step) / step) * step
    ego[b, 0] = min(max(y_new, 0.0), (p.n_lanes - 1.0) * p.lane_width_m)
    ego[b, 1] = min(max(ego[b, 1] + acc * p.dt_s, p.ego_speed_min_mps), p.ego_speed_max_mps)

    ego_moved = ego[b, 0] != y_old
    ego_braked = acc <= -p.rss_brake_min_mps2
    hit, hit_dx = -1, np.inf
    for i in range(n):
        _track(b, i, ego, veh, p, ego_moved, ego_braked, False)
        dx = abs(veh[b, i, V_DX])
        if dx < p.collision_length_m and veh[b, i, V_OVERLAP] > 0.5 and dx < hit_dx:
            hit, hit_dx = i, dx
    collided = hit >= 0
    causes[b, 0] = int(veh[b, hit, V_CAUSE]) if collided else _rss.CAUSE_NONE
    causes[b, 1] = hit  # the vehicle hit (the nearest where several overlap), -1 without a collision
    flags[b, F_RESPONSIBLE] = collided and (veh[b, hit, V_EGO_CAUSED] > 0.5
                                            or veh[b, hit, V_NO_RESPONSE] > 0.5)
    _observe(b, ego, veh, n_traffic, p, state)
    _normalize(b, state, affine, obs)
    fc_dx, fc_dv = state[b, 5], state[b, 6]
    margin = _front_margin(fc_dx, fc_dv, p.rule_front_time_s, p.rule_front_gap_m)
    violation = fc_dx < p.sensing_range_m and margin <= 0.0
    _reward(b, state, collided, violation, p, scalars)
    t[b] += 1
    flags[b, F_COLLISION] = collided
    flags[b, F_VIOLATION] = violation
    flags[b, F_LANE_CHANGE] = _lane_of(ego[b, 0], p.lane_width_m, p.n_lanes) != old_lane
    flags[b, F_TERMINATED] = collided
    flags[b, F_TRUNCATED] = (not collided) and t[b] >= p.episode_steps
    if autoreset and (flags[b, F_TERMINATED] or flags[b, F_TRUNCATED]):
        final_state[b, :] = state[b, :]
        final_obs[b, :] = obs[b, :]
        _reset_one(b, ego, veh, n_traffic, t, rng, p, speeds, cells)
        _observe(b, ego, veh, n_traffic, p, state)
        _normalize(b, state, affine, obs)


# Two module-level loops rather than one function jitted twice: numba's cache keys on the function,
# not on the parallel flag, so one source function would share (and clobber) a cache entry.
# ``params`` is :meth:`KernelParams.to_array`; the kernels read ``p = params[0]`` by field name.
@nb.njit(cache=True)
def step_serial(ego, veh, n_traffic, t, rng, actions, params, speeds, cells, affine, state, obs,
                final_state, final_obs, scalars, flags, causes, autoreset):
    """Step every environment on one thread (lowest call overhead; used for small batches)."""
    for b in range(ego.shape[0]):
        _step_one(b, ego, veh, n_traffic, t, rng, actions, params, speeds, cells, affine, state, obs,
                  final_state, final_obs, scalars, flags, causes, autoreset)


@nb.njit(cache=True, parallel=True)
def step_parallel(ego, veh, n_traffic, t, rng, actions, params, speeds, cells, affine, state, obs,
                  final_state, final_obs, scalars, flags, causes, autoreset):
    """Step every environment, spreading them over numba's threads."""
    for b in nb.prange(ego.shape[0]):
        _step_one(b, ego, veh, n_traffic, t, rng, actions, params, speeds, cells, affine, state, obs,
                  final_state, final_obs, scalars, flags, causes, autoreset)


@nb.njit(cache=True)
def reset_serial(mask, ego, veh, n_traffic, t, rng, params, speeds, cells, affine, state, obs):
    """Reset the environments selected by ``mask``."""
    p = params[0]
    for b in range(ego.shape[0]):
        if mask[b]:
            _reset_one(b, ego, veh, n_traffic, t, rng, p, speeds, cells)
            _observe(b, ego, veh, n_traffic, p, state)
            _normalize(b, state, affine, obs)


@nb.njit(cache=True)
def start_tracking(b, ego, veh, n_traffic, params):
    """Begin collision attribution for environment ``b`` as it is now (after loading a scene)."""
    _start_tracking(b, ego, veh, n_traffic[b], params[0])


@nb.njit(cache=True)
def observe(b, ego, veh, n_traffic, params, state):
    """Rebuild the state of environment ``b`` from its arrays (after loading a scene)."""
    _observe(b, ego, veh, n_traffic, params[0], state)


assert STATE_DIM == 20
