"""Risk sources and shields named on the command line (docs/agent.md, "The predictive shield").

A source is ``persistence``, ``cv`` (constant velocity), ``idm``, ``risk:PATH`` (a ``fit-rnn``
artifact's risk head), ``margin:PATH`` (its point prediction's rule margin), ``oracle:N`` (the
simulator oracle with N samples) or ``module:attribute`` of your own (an object with ``name``,
``horizon``, ``history`` and ``risk(query, candidates)``, or a class or factory that makes one from the
highway config). A shield is ``none``, ``handcrafted``, ``SOURCE@TAU`` (the predictive shield alone) or
``handcrafted+SOURCE@TAU`` (stacked on the handcrafted one).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safelane.core.errors import ConfigError, UserCodeError
from safelane.predictor.config import MAX_STEPS
from safelane.rl.agent.predictive_shield import PredictiveShield
from safelane.rl.agent.risk import OracleRisk, RiskQuery, RiskSource
from safelane.rl.agent.safety import HandcraftedSafety, SafetyModule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states
from safelane.rl.highway.policies import Policy

from .shield_specs import BUILTIN_SOURCES, DEFAULT_HORIZON, ShieldSpec, check_source, parse_shield
from .user_code import _array, _made, bounded_steps, guarded, load_object, source_sha256


def build_source(spec: str, highway: HighwayConfig, horizon: int | None, policy: Policy | None = None,
                 seed: int = 0) -> RiskSource:
    """The source ``spec`` names, checked to estimate ``horizon`` steps ahead.

    Args:
        spec: the source (module docstring).
        highway: the environment (an artifact must match it).
        horizon: k of the run; a source with another horizon is refused (None: any, the baselines
            and the oracle at :data:`DEFAULT_HORIZON`).
        policy: the behaviour policy the oracle's copies roll (with the handcrafted shield).
        seed: seeds the oracle's copies.
    """
    check_source(spec)
    source = _built(spec, highway, DEFAULT_HORIZON if horizon is None else horizon, policy, seed)
    if horizon is not None and int(source.horizon) != horizon:
        raise ConfigError(f"risk source {spec} looks {source.horizon} steps ahead, this run {horizon} "
                          "(--risk-horizon)")
    return source


def check_shields(specs: list[str] | tuple[str, ...], highway: HighwayConfig, horizon: int,
                  policy: Policy | None) -> None:
    """Build every source the shields ``specs`` name once, so a bad one is refused before any work."""
    for source in dict.fromkeys(parse_shield(s).source for s in specs):
        if source is not None:
            build_source(source, highway, horizon, policy)


def _built(spec: str, highway: HighwayConfig, horizon: int, policy: Policy | None, seed: int) -> RiskSource:
    from . import point_risk as point

    if spec in BUILTIN_SOURCES:
        return {"persistence": point.persistence, "cv": point.constant_velocity, "idm": point.idm}[spec](
            highway, horizon)
    prefix, _, value = spec.partition(":")
    if prefix == "oracle":
        if policy is None:
            raise ConfigError(f"risk source {spec} needs the behaviour policy its copies roll")
        return OracleRisk(policy, int(value), horizon, seed, HandcraftedSafety(highway, 0.0))
    if prefix in ("risk", "margin"):
        from safelane.predictor.artifact import FrozenPredictor, environment_expectations

        predictor = FrozenPredictor.load(value, expect=environment_expectations(highway))
        if prefix == "margin":
            return point.artifact_margin(predictor, highway, spec)
        if not predictor.has_risk_head:
            raise ConfigError(f"risk source {spec}: the artifact has no risk head (fit-rnn --risk-head); "
                              f"use margin:{value} for its point prediction")
        return point.HeadRisk(predictor, spec)
    return user_risk_source(spec, highway)


class CheckedRiskSource:
    """A user's risk source held to :class:`~safelane.rl.agent.risk.RiskSource`.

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
                      convert=_array(np.float64))
        if out.shape != np.shape(candidates) or not (np.isfinite(out).all() and (out >= 0).all()
                                                       and (out <= 1).all()):
            raise UserCodeError(f"risk source {self.spec} must return probabilities in [0, 1] of shape "
                                f"{np.shape(candidates)}, got shape {out.shape}")
        return out


def user_risk_source(spec: str, highway: HighwayConfig) -> CheckedRiskSource:
    """A user's risk source (``risk(query, candidates)``, ``horizon``, ``history``), checked."""
    obj = load_object(spec, "risk source")
    made = _made(spec, "risk source", obj, "risk", highway, "risk(query, candidates)")
    return CheckedRiskSource(spec, made, source_sha256(obj))


def build_shield(spec: ShieldSpec, highway: HighwayConfig, num_envs: int, horizon: int,
                 policy: Policy | None = None, seed: int = 0, penalty: float = 0.0) -> SafetyModule | None:
    """The runtime shield of ``spec`` for ``num_envs`` environments (None for ``none``).

    Args:
        spec: the parsed shield.
        highway: the environment.
        num_envs: environments of the rollout.
        horizon: k of the predictive check's source.
        policy: the agent (the oracle's behaviour policy; its Q-values break the shield's ties).
        seed: seeds the oracle's copies.
        penalty: R of a replaced action (training; 0 in evaluation).
    """
    base = HandcraftedSafety(highway, penalty) if spec.handcrafted else None
    if spec.source is None:
        return base
    source = build_source(spec.source, highway, horizon, policy, seed)
    return PredictiveShield(source, spec.threshold, num_envs, base, q_preference(policy, highway), penalty)


def training_shield(spec: str, highway: HighwayConfig, num_envs: int, penalty: float
                    ) -> PredictiveShield:
    """The predictive shield of ``train-agent --shield SOURCE@TAU``, after the handcrafted module.

    Its base is the handcrafted module (the trainer has already applied it; the base decides what the
    predictive check may choose). The trainer attaches it to its agents: an oracle source rolls each
    agent's current greedy policy, and ties are broken by its Q-values.
    """
    parsed = parse_shield(spec)
    if parsed.source is None or parsed.handcrafted:
        raise ConfigError(f"train-agent shield {spec!r} must be SOURCE@TAU (it stacks on the handcrafted "
                          "module of the shielded variants)")
    source = build_source(parsed.source, highway, None, policy=_LATE_BOUND)
    base = HandcraftedSafety(highway, 0.0)
    return PredictiveShield(source, parsed.threshold, num_envs, base, None, penalty)


class _LateBound:
    """The oracle's behaviour policy before the trainer binds its agents (never acts)."""

    def act(self, obs, states):
        raise ConfigError("the oracle source is not bound to the agents being trained")


_LATE_BOUND = _LateBound()


def q_preference(policy: Policy | None, highway: HighwayConfig):
    """The agent's Q-values on physical states, or None for a policy without them."""
    q = getattr(policy, "q", None)
    if q is None:
        return None
    return lambda states, rows: q(normalize_states(states, highway))
