"""Reward terms of the paper's eqs. (2)-(4), one small function each.

The functions are plain arithmetic, so the same code runs on numpy arrays (analysis, tests) and is
compiled by numba for scalars inside the simulator kernel. All terms are <= 0; a perfect step earns 0.

>>> float(speed_reward(30.0, 30.0)), float(gap_reward(50.0, 20.0))
(0.0, 0.0)
"""

from __future__ import annotations

import numpy as np


def speed_reward(v_mps, v_des_mps):
    """Seed eq. (2): ``exp(-(v - v_des)^2 / 10) - 1``."""
    return np.exp(-((v_mps - v_des_mps) ** 2) / 10.0) - 1.0


def lane_reward(y_m, y_des_m):
    """Seed eq. (3): ``exp(-(y - y_des)^2 / 10) - 1``."""
    return np.exp(-((y_m - y_des_m) ** 2) / 10.0) - 1.0


def gap_reward(d_lead_m, d_safe_m):
    """Seed eq. (4): ``exp(-(d_lead - d_safe)^2 / (10 d_safe)) - 1`` when closer than d_safe, else 0."""
    closer = d_lead_m < d_safe_m
    # Arithmetic instead of a branch, so numpy arrays and numba scalars share it; + 0.0 turns the
    # -0.0 of "False * negative" into 0.0.
    return closer * (np.exp(-((d_lead_m - d_safe_m) ** 2) / (10.0 * d_safe_m)) - 1.0) + 0.0


def safe_distance(v_ego_mps, v_lead_mps, gap_min_m, gap_time_s):
    """d_safe "subject to traffic": a constant gap plus seconds of closing speed."""
    return gap_min_m + gap_time_s * np.maximum(v_ego_mps - v_lead_mps, 0.0)


REWARD_TERMS = ("speed", "lane", "gap", "collision")
"""Names of the logged reward terms, in the order the simulator reports them."""
