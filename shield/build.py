"""Risk sources and shields built from their names: the one walk from a spec to a runtime module.

:func:`build_source` looks the name up in the registry (:data:`safelane.shield.specs.SOURCES`), imports
the entry's module and calls its builder with a :class:`SourceContext`; a name the registry does not
hold is a user's ``module:attribute`` (:mod:`safelane.shield.sources.user`). :func:`build_shield` wraps
the source in the predictive shield (:class:`~safelane.shield.predictive.PredictiveShield`), on top of
the handcrafted one where the spec stacks them. See docs/agent.md, "The predictive shield".
"""

from __future__ import annotations

import importlib

from safelane.core.errors import ConfigError
from safelane.rl.agent.safety import HandcraftedSafety, SafetyModule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states
from safelane.rl.highway.policies import Policy
from safelane.shield.predictive import PredictiveShield
from safelane.shield.query import RiskSource, SourceContext
from safelane.shield.sources.user import user_risk_source
from safelane.shield.specs import DEFAULT_HORIZON, ShieldSpec, parse_shield, resolve


def build_source(spec: str, highway: HighwayConfig, horizon: int | None, policy: Policy | None = None,
                 seed: int = 0) -> RiskSource:
    """The source ``spec`` names, checked to estimate ``horizon`` steps ahead.

    Args:
        spec: a registered source (:func:`safelane.shield.specs.source_names`) or ``module:attribute``.
        highway: the environment (an artifact must match it).
        horizon: k of the run; a source with another horizon is refused (None: any, the baselines
            and the oracle at :data:`~safelane.shield.specs.DEFAULT_HORIZON`).
        policy: the behaviour policy the oracle's copies roll (with the handcrafted shield).
        seed: seeds the oracle's copies.
    """
    kind, argument = resolve(spec)
    if kind is None:
        source = user_risk_source(spec, highway)
    else:
        module, _, function = kind.builder.partition(":")
        context = SourceContext(spec, highway, DEFAULT_HORIZON if horizon is None else horizon, policy, seed)
        source = getattr(importlib.import_module(module), function)(argument, context)
    if horizon is not None and int(source.horizon) != horizon:
        raise ConfigError(f"risk source {spec} looks {source.horizon} steps ahead, this run {horizon} "
                          "(--risk-horizon)")
    return source


def check_shields(specs: list[str] | tuple[str, ...], highway: HighwayConfig, horizon: int,
                  policy: Policy | None) -> None:
    """Build every source the shields ``specs`` name once, so a bad one is refused before any work."""
    for spec in {parse_shield(s).label: parse_shield(s) for s in specs}.values():
        if spec.source is not None:
            threshold_of(spec, build_source(spec.source, highway, horizon, policy))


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
    return PredictiveShield(source, threshold_of(spec, source), num_envs, base, q_preference(policy, highway),
                            penalty)


def threshold_of(spec: ShieldSpec, source: RiskSource) -> float:
    """The shield's τ: as written, or (``@recorded``) the one the source's artifact recorded."""
    if not spec.recorded:
        return float(spec.threshold)
    recorded = getattr(source, "recorded_threshold", None)
    if recorded is None:
        raise ConfigError(f"shield {spec.label}: the artifact records no threshold (fit-rnn "
                          "--per-action-risk records one where one reaches --risk-precision on validation); "
                          "give τ")
    return float(recorded)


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
    return PredictiveShield(source, threshold_of(parsed, source), num_envs, base, None, penalty)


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
