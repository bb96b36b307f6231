"""The agent's greedy policy: argmax of one DDQN parameter row's Q-values.

It has the same ``act`` as the scripted policies of :mod:`safelane.rl.highway.policies`, so every policy is
judged by the same code).
"""

from __future__ import annotations

import numpy as np


class GreedyQPolicy:
    """The greedy policy of one DDQN agent's parameter row (see :mod:`.qnet`)."""

    def __init__(self, theta_row: np.ndarray) -> None:
        self.theta = np.ascontiguousarray(theta_row, dtype=np.float32)[None]

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """argmax_a Q(obs, a)."""
        return self.q(obs).argmax(axis=1)

    def q(self, obs: np.ndarray) -> np.ndarray:
        """Q-values ``(n, 8)`` of observations ``(n, 20)`` (a predictive shield breaks ties by them)."""
        from safelane.rl.agent.qnet import q_values  # numba's kernels load only when an agent acts

        return q_values(self.theta, obs[None])[0]
