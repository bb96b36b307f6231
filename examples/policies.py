"""Your own driving policy, collected, evaluated and recorded by safelane's commands.

A policy is any object with ``act(obs, states) -> actions``: ``obs`` are the normalized observations
the env's agent sees and ``states`` the physical affordance indicators (m, m/s), both ``(B, 20)``;
it returns ``B`` actions in 0..7 (``safelane.core.definitions.Action``). Name it on the command line
as ``module:attribute``; a class (or any callable) is called with the highway config first::

    safelane collect --policy examples.policies:TimeGap --episodes 12 --dataset timegap --store runs/store
    safelane evaluate --policy examples.policies:TimeGap --episodes 30 --traffic 5,25 --out runs/eval-timegap
"""

from __future__ import annotations

import numpy as np

from safelane.core.definitions import EGO_V, Action, slot_index
from safelane.rl.highway.config import HighwayConfig

FRONT_DX = slot_index("FC", "dx")


class TimeGap:
    """Keep the lane and a time gap to the vehicle ahead: brake inside it, speed up well outside it.

    Args:
        config: the highway (its sensing range tells an empty slot).
        gap_s: the time gap to keep.
    """

    def __init__(self, config: HighwayConfig, gap_s: float = 2.5) -> None:
        self.range_m, self.gap_s = config.sensing_range_m, gap_s

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Brake when the front gap is under ``gap_s`` seconds of speed, accelerate above twice that."""
        speed = np.maximum(states[:, EGO_V], 1.0)
        gap = np.where(states[:, FRONT_DX] < self.range_m, states[:, FRONT_DX], np.inf)
        return np.select([gap < self.gap_s * speed, gap > 2 * self.gap_s * speed],
                         [int(Action.BRAKE), int(Action.ACCELERATE)], int(Action.MAINTAIN))
