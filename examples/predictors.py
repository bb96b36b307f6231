"""Your own k-step predictor as the learned module of ``train-agent --safety both``.

A predictor is any object with ``predict(states, actions) -> futures``, physical states
``(n, h, 20)`` and actions ``(n, h)`` in, ``(n, k, 20)`` predicted states out, and ``metadata`` with
``history`` (h) and ``horizon`` (k); a class (or any callable) is called with the highway config
first. The learned module flags a transition whose predicted futures break the rule::

    safelane train-agent --safety both --predictor examples.predictors:Physics --episodes 3 --run-dir runs/cv
"""

from __future__ import annotations

import numpy as np

from safelane.predictor.baselines import constant_velocity
from safelane.rl.highway.config import HighwayConfig


class Physics:
    """Constant velocity: every observed vehicle keeps its relative speed (the LSTM's physics baseline).

    Args:
        config: the highway (its step and sensing range).
        horizon: steps ahead (k).
    """

    def __init__(self, config: HighwayConfig, horizon: int = 5) -> None:
        self.config = config
        self.metadata = {"history": 1, "horizon": horizon}

    def predict(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Constant-velocity futures of the last state of each window."""
        return constant_velocity(states, self.metadata["horizon"], self.config.dt_s,
                                 self.config.sensing_range_m).astype(np.float32)
