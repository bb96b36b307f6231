"""safelane.rl: the highway simulator, its gymnasium envs, the safety rule and policies.

Importing this package registers ``safelane/Highway-v0`` with gymnasium.
"""

from __future__ import annotations

import gymnasium as gym

from .config import HighwayConfig, RewardConfig, SafetyRuleConfig, TrafficConfig
from .definitions import ACTION_NAMES, FEATURE_NAMES, N_ACTIONS, STATE_DIM, Action
from .errors import ActionError, ConfigError, EnvStateError, SafelaneError
from .sim import HighwaySim, StepResult, TrafficKinematics

ENV_ID = "safelane/Highway-v0"
"""The gymnasium id of the highway (single env and ``vector_entry_point``)."""

if ENV_ID not in gym.registry:
    gym.register(
        id=ENV_ID,
        entry_point="safelane.rl.env:HighwayEnv",
        vector_entry_point="safelane.rl.env:HighwayVectorEnv",
        disable_env_checker=False,
    )

__all__ = [
    "ACTION_NAMES", "ENV_ID", "FEATURE_NAMES", "N_ACTIONS", "STATE_DIM", "Action", "ActionError",
    "ConfigError", "EnvStateError", "HighwayConfig", "HighwaySim", "RewardConfig",
    "SafelaneError", "SafetyRuleConfig", "StepResult", "TrafficConfig", "TrafficKinematics",
]
