"""Risk sources from the physics baselines' point predictions (``persistence``, ``cv``, ``idm``).

- :func:`persistence`: the rule margin now (the future equals the present; no candidate changes it);
- :func:`constant_velocity`: the candidate's one-step outcome with traffic at constant speed (the
  handcrafted check's model), then every slot at its relative speed for the remaining k - 1 steps;
- :func:`idm`: the visible traffic rolled with the simulator's IDM, the ego by the candidate.

:class:`PointRisk` turns any point predictor into a source (the artifact's ``margin:PATH`` too). A point
prediction becomes a probability through the logistic of its least rule margin over the k
states (:func:`~safelane.shield.query.margin_probability`: a margin of 0 m is 0.5); it ranks windows
exactly as the margin does, so its AUPRC is the predictor report's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from safelane.predictor import baselines
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import predict_constant_speed, static_margin
from safelane.shield.query import RiskQuery, margin_probability

if TYPE_CHECKING:
    from safelane.shield.query import SourceContext

Predict = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``(n, k, 20)`` physical states for windows ``states (n, h, 20)`` and ``actions (n, h)``."""


class PointRisk:
    """A point predictor as a risk source: the logistic of its least predicted rule margin.

    Args:
        name: the source's name in reports.
        predict: the k-step prediction of a window.
        config: the highway (the rule).
        horizon: k.
        history: h, the states the prediction looks at.
        sha256: the digest of the artifact it loads (None for the physics baselines).
    """

    targets = ("violation",)

    def __init__(self, name: str, predict: Predict, config: HighwayConfig, horizon: int, history: int = 1,
                 sha256: str | None = None) -> None:
        self.name, self.predict, self.config = name, predict, config
        self.horizon, self.history, self.sha256 = int(horizon), int(history), sha256

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """``(E, C)`` probabilities of the windows with each candidate as the last action."""
        states, actions = query.windows(candidates)
        predicted = np.asarray(self.predict(states, actions), dtype=np.float64)
        margin = static_margin(predicted, self.config).min(axis=1)
        return margin_probability(margin).reshape(np.shape(candidates))


def persistence(config: HighwayConfig, horizon: int) -> PointRisk:
    """The rule margin of the present state, whatever the candidate."""
    return PointRisk("persistence", lambda s, a: baselines.persistence(s, horizon), config, horizon)


def constant_velocity(config: HighwayConfig, horizon: int) -> PointRisk:
    """The candidate's constant-speed step, then constant relative velocity."""
    def predict(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        first = predict_constant_speed(np.asarray(states, np.float64)[:, -1], actions[:, -1], config)
        rest = baselines.constant_velocity(first[:, None], horizon - 1, config.dt_s, config.sensing_range_m)
        return np.concatenate([first[:, None], rest], axis=1)

    return PointRisk("cv", predict, config, horizon)


def idm(config: HighwayConfig, horizon: int) -> PointRisk:
    """The simulator's IDM for the visible traffic, the candidate for the ego."""
    return PointRisk("idm", lambda s, a: baselines.idm(s, a, horizon, config), config, horizon)


def build_persistence(_: str, context: SourceContext) -> PointRisk:
    """``persistence`` at the run's horizon."""
    return persistence(context.highway, context.horizon)


def build_constant_velocity(_: str, context: SourceContext) -> PointRisk:
    """``cv`` at the run's horizon."""
    return constant_velocity(context.highway, context.horizon)


def build_idm(_: str, context: SourceContext) -> PointRisk:
    """``idm`` at the run's horizon."""
    return idm(context.highway, context.horizon)
