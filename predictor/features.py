"""What the predictor sees and predicts: presence bits, feature groups and normalization.

Empty slots carry sentinels (``dx = ±120``, ``dv = 32 - v`` or ``22 - v``, ``dy`` = lane offset). They are
handled deliberately: a presence bit per slot (``|dx| < sensing range``) is added to the input, and a
slot that is empty in a target state is masked out of the loss and of the metrics, so the model is
never asked to regress a sentinel jump when a vehicle leaves or enters sensing range.
"""

from __future__ import annotations

from typing import Final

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


assert len(FEATURE_NAMES) == STATE_DIM
