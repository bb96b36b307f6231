"""Your own risk source for the predictive shield (docs/agent.md, "The predictive shield").

A risk source has a ``name``, a ``horizon`` k and a ``history`` h, and answers
``risk(query, candidates) -> (E, C)``: for each of E environments and each of its C candidate actions,
the probability of a rule violation within k steps. ``query.states`` holds the last h physical states
``(E, h, 20)``, the current one last; ``query.actions`` the actions executed after them (the last column
is the candidate's place; ``query.windows(candidates)`` fills it for a predictor that reads windows).
Name it on the command line as ``module:attribute``; a class (or any callable) is called with the
highway config first. It shields a rollout, and is one more point on the shield report's curve::

    safelane simulate --episodes 20 --num-envs 10 --shield handcrafted+examples.risk:Headway@0.5
    safelane evaluate --policy rule --episodes 10 --out runs/eval-headway \
        --shield handcrafted --shield handcrafted+examples.risk:Headway@0.5
"""

from __future__ import annotations

import numpy as np

from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import predict_constant_speed


class Headway:
    """Risk from the time headway to the front vehicle after the candidate's one-step outcome.

    The outcome is the handcrafted check's constant-speed prediction; a headway of ``unsafe_s`` or less
    is certain risk, of ``safe_s`` or more none, linear between.

    Args:
        config: the highway.
        unsafe_s: headway of risk 1 [s].
        safe_s: headway of risk 0 [s].
    """

    name = "headway"
    horizon = 5
    history = 1

    def __init__(self, config: HighwayConfig, unsafe_s: float = 0.3, safe_s: float = 1.0) -> None:
        self.config, self.unsafe_s, self.safe_s = config, unsafe_s, safe_s

    def risk(self, query, candidates: np.ndarray) -> np.ndarray:
        """``(E, C)`` risks of each environment's candidate actions."""
        e, c = candidates.shape
        now = np.repeat(np.asarray(query.states[:, -1], dtype=np.float64), c, axis=0)
        outcome = predict_constant_speed(now, candidates.reshape(-1), self.config)
        gap_m = outcome[:, 5]                       # the front-centre slot's dx
        headway_s = gap_m / np.maximum(outcome[:, 1], 1.0)
        risk = (self.safe_s - headway_s) / (self.safe_s - self.unsafe_s)
        return np.clip(risk, 0.0, 1.0).reshape(e, c)
