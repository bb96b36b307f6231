"""The agent's normalized observation: an affine map of the 20 physical affordance indicators.

``ego_y / lane_width``, ``(v - v_min) / (v_max - v_min)`` and, per slot, ``dx / sensing_range``,
``dv / (v_max - v_min)``, ``dy / lane_width`` (with the default config: ``d/120``, ``(v - 22)/10``,
``dv/10``, ``y/3.6``). Datasets store physical units; this is the one place that maps them.

>>> import numpy as np
>>> from safelane.rl.highway.config import HighwayConfig
>>> obs = normalize_states(np.r_[3.6, 27.0, [60.0, -5.0, 3.6] * 6], HighwayConfig())
>>> obs[:5].round(3).tolist()
[1.0, 0.5, 0.5, -0.5, 1.0]
"""

from __future__ import annotations

import numpy as np

from safelane.core.definitions import STATE_DIM
from safelane.rl.highway.config import HighwayConfig


def observation_affine(cfg: HighwayConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(scale, offset)`` such that ``obs = state * scale + offset``."""
    span = max(cfg.ego_speed_max_mps - cfg.ego_speed_min_mps, 1e-9)
    scale = np.empty(STATE_DIM)
    offset = np.zeros(STATE_DIM)
    scale[0] = 1.0 / cfg.lane_width_m
    scale[1] = 1.0 / span
    offset[1] = -cfg.ego_speed_min_mps / span
    scale[2::3] = 1.0 / cfg.sensing_range_m
    scale[3::3] = 1.0 / span
    scale[4::3] = 1.0 / cfg.lane_width_m
    return scale, offset


def normalize_states(states: np.ndarray, cfg: HighwayConfig) -> np.ndarray:
    """Normalized float32 observations of physical states ``(..., 20)``."""
    scale, offset = observation_affine(cfg)
    return (np.asarray(states) * scale + offset).astype(np.float32)


def observation_bounds(cfg: HighwayConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of every normalized observation component."""
    span = max(cfg.ego_speed_max_mps - cfg.ego_speed_min_mps, 1e-9)
    v_lo = min(cfg.traffic.speed_min_mps, *cfg.traffic.speed_choices_mps, cfg.ego_speed_min_mps)
    v_hi = max(*cfg.traffic.speed_choices_mps, cfg.ego_speed_max_mps)
    low = np.empty(STATE_DIM, dtype=np.float32)
    high = np.empty(STATE_DIM, dtype=np.float32)
    low[0], high[0] = 0.0, cfg.n_lanes - 1
    low[1], high[1] = 0.0, 1.0
    low[2::3], high[2::3] = -1.0, 1.0
    low[3::3] = (v_lo - cfg.ego_speed_max_mps) / span
    high[3::3] = (v_hi - cfg.ego_speed_min_mps) / span
    low[4::3], high[4::3] = -2.0, 2.0
    return low, high
