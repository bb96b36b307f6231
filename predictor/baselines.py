"""Physics baselines every learned predictor is compared with, at every horizon step.

- persistence: the future equals the present, ``s_{t+j} = s_t``;
- constant relative velocity: every occupied slot keeps its relative speed, so
  ``dx_{t+j} = dx_t + j * dt * dv_t`` while ``dv``, ``dy`` and the ego stay as they are; empty
  slots keep their sentinel.

>>> import numpy as np
>>> s = np.r_[3.6, 27.0, [30.0, -2.0, 0.0] + [120.0, 5.0, 0.0] * 5][None, None]
>>> constant_velocity(s, horizon=2, dt_s=1.0)[0, :, 2].tolist()
[28.0, 26.0]
"""

from __future__ import annotations

import numpy as np

from .features import DV_COLUMNS, DX_COLUMNS, presence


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
