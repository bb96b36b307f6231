"""Build the dynamically-learned safety module from a frozen predictor artifact.

The module itself (:class:`safelane.rl.agent.learned_safety.LearnedSafety`) depends only on a small
predictor protocol; this is where ``training`` fills it with a :class:`FrozenPredictor`, so ``rl``
imports nothing from ``predictor``.
"""

from __future__ import annotations

import os

from safelane.core.checks import is_object_spec
from safelane.core.errors import ConfigError
from safelane.predictor.artifact import FrozenPredictor, environment_expectations
from safelane.rl.agent.config import LearnedSafetyConfig
from safelane.rl.agent.learned_safety import LearnedSafety
from safelane.rl.highway.config import HighwayConfig

from .user_code import user_predictor


def load_learned_safety(path: str | os.PathLike, config: HighwayConfig, penalty: float,
                        num_envs: int, learned: LearnedSafetyConfig | None = None) -> LearnedSafety:
    """Load a predictor artifact that must match ``config`` (features, actions, dt, sensing range).

    Args:
        path: the artifact (``predictor.safetensors``), or ``module:attribute`` of your own k-step
            predictor (``predict(states, actions)`` and ``metadata`` with ``history`` and ``horizon``).
        config: the highway the agent drives.
        penalty: R_dynamic.
        num_envs: environments (one history each).
        learned: what the module flags (default: the point prediction's rule margin).

    Returns:
        The module, with the verified predictor.
    """
    learned = learned or LearnedSafetyConfig()
    if is_object_spec(str(path)):  # a user's own predictor, module:attribute
        if learned.signal != "point":
            raise ConfigError(f"the {learned.signal} signal needs a fit-rnn artifact with a risk head; "
                              f"{path} is your own predictor (use the point signal)")
        return LearnedSafety(user_predictor(str(path), config), config, penalty, num_envs)
    predictor = FrozenPredictor.load(path, expect=environment_expectations(config))
    if learned.signal == "point":
        return LearnedSafety(predictor, config, penalty, num_envs)
    return LearnedSafety(predictor, config, penalty, num_envs, risk_threshold(predictor, learned),
                         proportional=learned.risk_penalty == "proportional")


def risk_threshold(predictor: FrozenPredictor, learned: LearnedSafetyConfig) -> float:
    """The given threshold, else the one the artifact records; refused without a risk head."""
    if not predictor.has_risk_head:
        raise ConfigError(f"{predictor.path}: the risk signal needs a predictor with a risk head "
                          "(fit-rnn --risk-head)")
    if learned.risk_threshold is not None:
        return learned.risk_threshold
    recorded = predictor.risk_threshold
    if recorded is None or recorded.get("threshold") is None:
        why = "records no risk threshold" if recorded is None else \
            f"records none (no threshold reached precision {recorded['precision_target']} on validation)"
        raise ConfigError(f"{predictor.path} {why}; pass --risk-threshold")
    return float(recorded["threshold"])
