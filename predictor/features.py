"""What the predictor sees and predicts: presence bits, feature groups and normalization.

Empty slots carry sentinels (``dx = ±120``, ``dv = 32 - v`` or ``22 - v``, ``dy`` = lane offset). They are
handled deliberately: a presence bit per slot (``|dx| < sensing range``) is added to the input, and a
slot that is empty in a target state is masked out of the loss and of the metrics, so the model is
never asked to regress a sentinel jump when a vehicle leaves or enters sensing range.
"""

from __future__ import annotations

from typing import Final, NamedTuple

import numpy as np

from safelane.core.definitions import FEATURE_NAMES, N_ACTIONS, STATE_DIM

N_SLOTS: Final = 6
DX_COLUMNS: Final = tuple(range(2, STATE_DIM, 3))
DV_COLUMNS: Final = tuple(range(3, STATE_DIM, 3))
DY_COLUMNS: Final = tuple(range(4, STATE_DIM, 3))
FEATURE_GROUPS: Final = {"ego_y": (0,), "ego_v": (1,), "dx": DX_COLUMNS, "dv": DV_COLUMNS, "dy": DY_COLUMNS}
"""Columns of each feature group reported by the metrics."""
INPUT_DIM: Final = STATE_DIM + N_SLOTS + N_ACTIONS
"""Per-step input: normalized state, presence bits, one-hot action."""


def presence(states: np.ndarray, sensing_range_m: float = 120.0) -> np.ndarray:
    """``(..., 6)`` bool: a vehicle occupies the slot (not the sentinel).

    >>> presence(np.r_[3.6, 27.0, [50.0, 1.0, 3.6] + [120.0, 5.0, 0.0] * 5]).tolist()
    [True, False, False, False, False, False]
    """
    return np.abs(np.asarray(states)[..., list(DX_COLUMNS)]) < sensing_range_m


def feature_mask(states: np.ndarray, sensing_range_m: float = 120.0) -> np.ndarray:
    """``(..., 20)`` bool: which features of a state are real (ego always; slots when occupied)."""
    occupied = presence(states, sensing_range_m)
    mask = np.ones(np.shape(states), dtype=bool)
    for k in range(N_SLOTS):
        mask[..., 2 + 3 * k: 5 + 3 * k] = occupied[..., k: k + 1]
    return mask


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
        from .baselines import constant_velocity
        from .metrics import comparable_mask

        flat = states.reshape(-1, STATE_DIM).astype(np.float64)
        residual = targets.astype(np.float64) - constant_velocity(states, targets.shape[1], dt_s,
                                                                  sensing_range_m)
        mask = comparable_mask(states[:, -1], targets, sensing_range_m)
        count = np.maximum(mask.sum(axis=0), 1)
        scale = np.where(mask, np.abs(residual), 0).sum(axis=0) / count   # mean |residual|
        floor = 1e-3
        return cls(flat.mean(0).astype(np.float32), np.maximum(flat.std(0), floor).astype(np.float32),
                   np.maximum(scale, floor).astype(np.float32))


assert len(FEATURE_NAMES) == STATE_DIM
