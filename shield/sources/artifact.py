"""Risk sources from a ``fit-rnn`` artifact: its per-action head, its risk head and its point prediction.

- :class:`ActionRisk`: the per-action head (``--per-action-risk``), every candidate's risk from one
  encoding of the history (preferred by ``risk:PATH`` where the artifact has it);
- :class:`HeadRisk`: the artifact's risk head, ``P(violation within k)`` of the window whose last action
  is the candidate;
- :func:`artifact_margin`: its point prediction's least rule margin over the k states, through
  :class:`~safelane.shield.sources.physics.PointRisk`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from safelane.core.errors import ConfigError
from safelane.predictor.artifact_meta import environment_expectations
from safelane.rl.highway.config import HighwayConfig
from safelane.shield.query import RiskQuery
from safelane.shield.sources.physics import PointRisk

if TYPE_CHECKING:
    from safelane.predictor.artifact import FrozenPredictor
    from safelane.predictor.onnx_runtime import OnnxPredictor
    from safelane.shield.query import SourceContext


def artifact_margin(predictor: FrozenPredictor | OnnxPredictor, config: HighwayConfig, name: str
                    ) -> PointRisk:
    """The artifact's point prediction (its least rule margin)."""
    meta = predictor.metadata
    return PointRisk(name, predictor.predict, config, int(meta["horizon"]), int(meta["history"]),
                     predictor.sha256)


class _ArtifactSource:
    """A source read from an artifact: its name, its file's sha256, and the artifact's h and k.

    Args:
        predictor: the artifact.
        name: the source's name in reports.
    """

    targets = ("violation",)

    def __init__(self, predictor: FrozenPredictor | OnnxPredictor, name: str) -> None:
        self.predictor, self.name, self.sha256 = predictor, name, getattr(predictor, "sha256", None)
        self.horizon = int(predictor.metadata["horizon"])
        self.history = int(predictor.metadata["history"])


class HeadRisk(_ArtifactSource):
    """The risk head (``--risk-head``): ``P(violation within k)`` of the window ending in each candidate."""

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """``(E, C)`` probabilities from one batched call."""
        states, actions = query.windows(candidates)
        return self.predictor.predict_risk(states, actions)[:, -1].astype(np.float64).reshape(
            np.shape(candidates))


class ActionRisk(_ArtifactSource):
    """The artifact's per-action head (``--per-action-risk``): every candidate's risk from one encoding.

    One forward pass per query scores all 8 actions (:meth:`risk_all`); :meth:`risk` picks the
    candidates' columns from it. The window's last action (the candidate's place) is not looked at.
    """

    @property
    def recorded_threshold(self) -> float | None:
        """The τ the fit chose on its validation windows (``risk:PATH@recorded``), or None."""
        return (self.predictor.action_risk_threshold or {}).get("threshold")

    def risk_all(self, query: RiskQuery) -> np.ndarray:
        """``(E, 8)``: every action's probability, one batched forward pass."""
        return self.predictor.predict_action_risk(query.states, query.actions).astype(np.float64)

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """``(E, C)`` probabilities of the candidates (columns of :meth:`risk_all`)."""
        return np.take_along_axis(self.risk_all(query), np.asarray(candidates, dtype=np.int64), axis=1)


def _load(path: str, context: SourceContext) -> FrozenPredictor | OnnxPredictor:
    """The artifact at ``path`` (or its ONNX export, ``.onnx``: no torch), checked against the highway."""
    expect = environment_expectations(context.highway)
    if path.endswith(".onnx"):
        from safelane.predictor.onnx_runtime import OnnxPredictor

        return OnnxPredictor.load(path, expect=expect)
    from safelane.predictor.artifact import FrozenPredictor

    return FrozenPredictor.load(path, expect=expect)


def build_head(path: str, context: SourceContext) -> HeadRisk | ActionRisk:
    """``risk:PATH``: the artifact's per-action head if it has one, else its risk head (refused without)."""
    predictor = _load(path, context)
    if predictor.has_action_risk:
        return ActionRisk(predictor, context.spec)
    if not predictor.has_risk_head:
        raise ConfigError(f"risk source {context.spec}: the artifact has no risk head (fit-rnn --risk-head "
                          f"or --per-action-risk); use margin:{path} for its point prediction")
    return HeadRisk(predictor, context.spec)


def build_margin(path: str, context: SourceContext) -> PointRisk:
    """``margin:PATH``: the artifact's point prediction."""
    return artifact_margin(_load(path, context), context.highway, context.spec)
