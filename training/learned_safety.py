"""Build the dynamically-learned safety module from a frozen predictor artifact.

The module itself (:class:`safelane.rl.agent.learned_safety.LearnedSafety`) depends only on a small
predictor protocol; this is where ``training`` fills it with a :class:`FrozenPredictor`, so ``rl``
imports nothing from ``predictor``.
"""

from __future__ import annotations

import os

from safelane.predictor.artifact import FrozenPredictor, environment_expectations
from safelane.rl.agent.learned_safety import LearnedSafety
from safelane.rl.highway.config import HighwayConfig


def load_learned_safety(path: str | os.PathLike, config: HighwayConfig, penalty: float,
                        num_envs: int) -> LearnedSafety:
    """Load a predictor artifact that must match ``config`` (features, actions, dt, sensing range).

    Args:
        path: the artifact (``predictor.safetensors``).
        config: the highway the agent drives.
        penalty: R_dynamic.
        num_envs: environments (one history each).

    Returns:
        The module, with the verified predictor.
    """
    predictor = FrozenPredictor.load(path, expect=environment_expectations(config))
    return LearnedSafety(predictor, config, penalty, num_envs)
