"""A user's own risk source (``module:attribute``), held to the protocol behind the plug-in contract."""

from __future__ import annotations

from typing import Any

import numpy as np

from safelane.core.errors import ConfigError, UserCodeError
from safelane.core.plugins import as_array, guarded, load_object, made_from, source_sha256
from safelane.predictor.config import MAX_STEPS
from safelane.rl.highway.config import HighwayConfig
from safelane.shield.query import RiskQuery


def bounded_steps(value: Any) -> bool:
    """Whether ``value`` is a history or horizon a run can hold: an integer in 1..MAX_STEPS.

    A plug-in's ``history`` sizes every window the shield keeps (``num_envs x history x 20``): unbounded,
    ``10**8`` would grow to gigabytes before its first call.
    """
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and 1 <= value <= MAX_STEPS


class CheckedRiskSource:
    """A user's risk source held to :class:`~safelane.shield.query.RiskSource`.

    ``horizon`` and ``history`` must be positive integers; each ``risk`` must return finite ``(E, C)``
    probabilities in [0, 1]. Failures end in one line.

    Args:
        spec: its ``module:attribute``.
        source: the object.
        sha256: its source file's digest.
    """

    targets = ("violation",)

    def __init__(self, spec: str, source: Any, sha256: str | None) -> None:
        for key in ("horizon", "history"):
            value = getattr(source, key, None)
            if not bounded_steps(value):
                raise ConfigError(f"risk source {spec} needs an integer {key!r} in 1..{MAX_STEPS}, got "
                                  f"{value!r}")
        self.spec, self.source, self.sha256 = spec, source, sha256
        self.name, self.horizon, self.history = spec, int(source.horizon), int(source.history)

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """The source's probabilities, checked."""
        out = guarded(f"risk source {self.spec}", self.source.risk, query, candidates,
                      convert=as_array(np.float64))
        if out.shape != np.shape(candidates) or not (np.isfinite(out).all() and (out >= 0).all()
                                                       and (out <= 1).all()):
            raise UserCodeError(f"risk source {self.spec} must return probabilities in [0, 1] of shape "
                                f"{np.shape(candidates)}, got shape {out.shape}")
        return out


def user_risk_source(spec: str, highway: HighwayConfig) -> CheckedRiskSource:
    """A user's risk source (``risk(query, candidates)``, ``horizon``, ``history``), checked."""
    obj = load_object(spec, "risk source")
    made = made_from(spec, "risk source", obj, "risk", highway, "risk(query, candidates)")
    return CheckedRiskSource(spec, made, source_sha256(obj))
