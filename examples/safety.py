"""Your own safety module, trained beside the handcrafted one by ``train-agent``.

A safety module has a ``name`` (it names the ``overrides_<name>`` and ``violations_<name>`` columns
of ``metrics.csv``), a ``penalty`` R and the methods of ``safelane.rl.agent.safety.SafetyModule``:
``pre_action`` replaces unsafe chosen actions (the trainer stores the unsafe pair as a ``-R``
sample), ``post_action`` flags transitions whose reward becomes at most ``-R``, and
``episode_start`` / ``arrays`` / ``load`` keep any history it has across episodes and checkpoints.
Name it on the command line as ``module:attribute``; a class (or any callable) is called with the
highway config first. The same object shields any learner as ``SafetyShield(env, shield=...)``::

    safelane train-agent --safety-module examples.safety:SpeedLimit --episodes 3 --run-dir runs/limit
"""

from __future__ import annotations

import numpy as np

from safelane.core.definitions import EGO_V, Action
from safelane.rl.agent.safety import PostActionVerdict, PreActionVerdict
from safelane.rl.highway.config import HighwayConfig


class SpeedLimit:
    """Stay at or under a speed limit: no accelerating that would pass it, and a step above it is punished.

    Args:
        config: the highway (its step and ego acceleration).
        limit_mps: the speed limit [m/s] (the ego's range is 22-32 m/s by default).
        penalty: R of an overridden or violating step.
    """

    name = "speed_limit"

    def __init__(self, config: HighwayConfig, limit_mps: float = 27.0, penalty: float = 0.5) -> None:
        self.limit_mps, self.penalty = limit_mps, penalty
        self.step_mps = config.accel_mps2 * config.dt_s

    def pre_action(self, states: np.ndarray, actions: np.ndarray) -> PreActionVerdict:
        """Accelerating past the limit is unsafe; maintaining the speed replaces it."""
        margin = self.limit_mps - (states[:, EGO_V] + self.step_mps)  # speed left after accelerating
        unsafe = (actions == Action.ACCELERATE) & (margin < 0)
        return PreActionVerdict(unsafe, np.full(len(actions), int(Action.MAINTAIN)), margin)

    def post_action(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
                    collisions: np.ndarray) -> PostActionVerdict:
        """A step that ends above the limit is a violation (it goes to the collision buffer too)."""
        margin = self.limit_mps - next_states[:, EGO_V]
        return PostActionVerdict(margin < 0, margin, None, exclusive=False)

    def episode_start(self, mask: np.ndarray) -> None:
        """No history to reset."""

    def arrays(self) -> dict[str, np.ndarray]:
        """No state to checkpoint."""
        return {}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Nothing to restore."""
