"""A time-to-collision risk source (``ttc``): the paper's T_hb and T_b thresholds as a probability.

Each candidate's one-step outcome is the handcrafted check's constant-speed prediction; the risk is
then read from the time to collision with the vehicle ahead in the ego's lane slot (``front_ttc``): 1 at
or below the hard-brake time T_hb, 0 at or above the brake time T_b, linear between. The slot is the
one the state holds before the step, so a lane change is scored against the leader of the lane it
leaves (the source looks one step ahead and reads no other lane).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import front_ttc, predict_constant_speed
from safelane.shield.query import RiskQuery

if TYPE_CHECKING:
    from safelane.shield.query import SourceContext


class TimeToCollision:
    """Risk from the time to collision after the candidate's constant-speed step.

    Args:
        config: the highway (its rule's ``hard_brake_ttc_s`` and ``brake_ttc_s``).
        horizon: k the source reports (it looks one step ahead whatever k is).
    """

    history = 1
    targets = ("violation",)

    def __init__(self, config: HighwayConfig, horizon: int) -> None:
        self.config, self.horizon, self.name = config, int(horizon), "ttc"

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """``(E, C)`` risks in [0, 1] of every candidate."""
        states, actions = query.windows(candidates)
        ttc = front_ttc(predict_constant_speed(np.asarray(states, np.float64)[:, -1], actions[:, -1],
                                               self.config), self.config)
        rule = self.config.rule
        span = rule.brake_ttc_s - rule.hard_brake_ttc_s
        if span <= 0:
            risk = (ttc <= rule.hard_brake_ttc_s).astype(np.float64)
        else:
            risk = np.clip((rule.brake_ttc_s - ttc) / span, 0.0, 1.0)
        return risk.reshape(np.shape(candidates))


def build(_: str, context: SourceContext) -> TimeToCollision:
    """``ttc`` at the run's horizon."""
    return TimeToCollision(context.highway, context.horizon)
