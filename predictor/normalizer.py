"""The predictor's normalization: per-feature statistics of the training windows.

It sits above :mod:`.features`, :mod:`.baselines` and :mod:`.metrics` (its output unit is the residual
from the constant-velocity baseline over comparable features), so those three import one another in one
direction only.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from safelane.core.definitions import STATE_DIM

from .baselines import constant_velocity
from .metrics import comparable_mask


class Normalizer(NamedTuple):
    """Per-feature statistics from the training split only.

    ``state_mean``/``state_std`` standardize the input states. ``delta_std`` scales the head's output:
    the residual of the target from the constant-velocity extrapolation, per horizon step and feature
    (``(k, 20)``: step 1 errors are much smaller than step k's and would otherwise count for little in
    the loss). The scale is the mean absolute residual, not the standard deviation: residuals are
    heavy-tailed (constant velocity is exact for most windows at step 1, while a slot that changes
    vehicle jumps by tens of metres), and a std-sized unit would make a small output error of the
    network cost decimetres on the typical window. Only comparable features count (a sentinel jump
    would otherwise set the scale of a slot).
    """

    state_mean: np.ndarray
    state_std: np.ndarray
    delta_std: np.ndarray
    """``(k, 20)`` output unit: mean absolute residual per horizon step and feature."""

    @classmethod
    def fit(cls, states: np.ndarray, targets: np.ndarray, dt_s: float = 1.0,
            sensing_range_m: float = 120.0) -> Normalizer:
        """Statistics of training windows ``states (n, h, 20)`` and ``targets (n, k, 20)``."""
        flat = states.reshape(-1, STATE_DIM).astype(np.float64)
        residual = targets.astype(np.float64) - constant_velocity(states, targets.shape[1], dt_s,
                                                                  sensing_range_m)
        mask = comparable_mask(states[:, -1], targets, sensing_range_m)
        count = np.maximum(mask.sum(axis=0), 1)
        scale = np.where(mask, np.abs(residual), 0).sum(axis=0) / count   # mean |residual|
        floor = 1e-3
        return cls(flat.mean(0).astype(np.float32), np.maximum(flat.std(0), floor).astype(np.float32),
                   np.maximum(scale, floor).astype(np.float32))
