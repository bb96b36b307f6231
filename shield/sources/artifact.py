"""Risk sources from a ``fit-rnn`` artifact: its risk head and its point prediction.

- :class:`HeadRisk`: the artifact's risk head, ``P(violation within k)`` of the window whose last action
  is the candidate;
- :func:`artifact_margin`: its point prediction's least rule margin over the k states, through
  :class:`~safelane.shield.sources.physics.PointRisk`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from safelane.core.errors import ConfigError
from safelane.predictor.artifact import FrozenPredictor, environment_expectations
from safelane.rl.highway.config import HighwayConfig
from safelane.shield.query import RiskQuery
from safelane.shield.sources.physics import PointRisk

if TYPE_CHECKING:
    from safelane.shield.query import SourceContext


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


def _load(path: str, context: SourceContext) -> FrozenPredictor:
    """The artifact at ``path``, checked against the run's highway."""
    return FrozenPredictor.load(path, expect=environment_expectations(context.highway))


def build_head(path: str, context: SourceContext) -> HeadRisk:
    """``risk:PATH``: the artifact's risk head (refused for an artifact without one)."""
    predictor = _load(path, context)
    if not predictor.has_risk_head:
        raise ConfigError(f"risk source {context.spec}: the artifact has no risk head (fit-rnn --risk-head); "
                          f"use margin:{path} for its point prediction")
    return HeadRisk(predictor, context.spec)


def build_margin(path: str, context: SourceContext) -> PointRisk:
    """``margin:PATH``: the artifact's point prediction."""
    return artifact_margin(_load(path, context), context.highway, context.spec)
