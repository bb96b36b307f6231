"""The shield from Python: a risk source by its name, with your own agent as the policy it rolls.

``safelane.risk_source(spec, policy=...)`` builds any source the command line names (the registry of
:mod:`safelane.shield.specs`, or ``module:attribute``), and ``safelane.PredictiveShield(source, τ,
...)`` turns it into a safety module that ``safelane.SafetyShield`` puts in front of any learner; its
``q_values=`` takes your agent's Q-values for ties. What an agent may be is said in
:mod:`safelane.shield.agents`. docs/api.md runs it with a Stable-Baselines3 model.
"""

from __future__ import annotations

from typing import Any

from safelane.rl.highway.config import HighwayConfig
from safelane.shield.agents import as_policy, q_values_of
from safelane.shield.query import RiskSource

__all__ = ["as_policy", "q_values_of", "risk_source"]


def risk_source(spec: str, *, config: HighwayConfig | None = None, horizon: int | None = None,
                policy: Any = None, seed: int = 0) -> RiskSource:
    """The risk source the command line's ``spec`` names, from Python.

    Args:
        spec: a built-in source as ``--shield`` writes it (the help of ``shield-report`` lists them; an
            artifact's path may be its ``.safetensors`` or its ``export-predictor`` ``.onnx``), or
            ``module:attribute`` of your own.
        config: the highway the source runs on (the default one if None; an artifact must match it).
        horizon: k; a source with another is refused (None: the source's own).
        policy: the agent the simulator oracle's copies roll after the candidate (what
            :func:`~safelane.shield.agents.as_policy` takes); only the oracle needs one.
        seed: seeds the oracle's copies.
    """
    from safelane.shield.build import build_source

    adapted = None if policy is None else as_policy(policy)
    return build_source(spec, config or HighwayConfig(), horizon, adapted, seed)
