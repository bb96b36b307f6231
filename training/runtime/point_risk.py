"""Risk sources from point predictions and from a ``fit-rnn`` artifact (:mod:`safelane.rl.agent.risk`).

The protocol is in ``rl``, the baselines and the artifact in ``predictor``: this is where ``training``
joins them, so neither package imports the other.

- :func:`persistence`: the rule margin now (the future equals the present; no candidate changes it);
- :func:`constant_velocity`: the candidate's one-step outcome with traffic at constant speed (the
  handcrafted check's model), then every slot at its relative speed for the remaining k - 1 steps;
- :func:`idm`: the visible traffic rolled with the simulator's IDM, the ego by the candidate;
- :class:`HeadRisk`: the artifact's risk head, ``P(violation within k)`` of the window whose last action
  is the candidate;
- ``margin`` of an artifact (:func:`artifact_margin`): its point prediction's rule margin.

A point prediction becomes a probability through the logistic of its least rule margin over the k
states (:func:`~safelane.rl.agent.risk.margin_probability`: a margin of 0 m is 0.5); it ranks windows
exactly as the margin does, so its AUPRC is the predictor report's.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from safelane.predictor import baselines
from safelane.predictor.artifact import FrozenPredictor
from safelane.rl.agent.risk import RiskQuery, margin_probability
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import predict_constant_speed, static_margin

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


def artifact_margin(predictor: FrozenPredictor, config: HighwayConfig, name: str) -> PointRisk:
    """The artifact's point prediction (its least rule margin)."""
    meta = predictor.metadata
    return PointRisk(name, predictor.predict, config, int(meta["horizon"]), int(meta["history"]),
                     predictor.sha256)


class HeadRisk:
    """The artifact's risk head: ``P(violation within k)`` of the window ending in the candidate.

    Args:
        predictor: an artifact fitted with ``--risk-head``.
        name: the source's name in reports.
    """

    targets = ("violation",)

    def __init__(self, predictor: FrozenPredictor, name: str) -> None:
        self.predictor, self.name, self.sha256 = predictor, name, getattr(predictor, "sha256", None)
        self.horizon = int(predictor.metadata["horizon"])
        self.history = int(predictor.metadata["history"])

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """``(E, C)`` probabilities from one batched call."""
        states, actions = query.windows(candidates)
        return self.predictor.predict_risk(states, actions)[:, -1].astype(np.float64).reshape(
            np.shape(candidates))
