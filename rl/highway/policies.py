"""Scripted policies: uniformly random actions and the ``rule`` baseline a user would pick over RL.

Policies map a batch of physical states ``(B, 20)`` to actions ``(B,)``; they are the same objects the
evaluation loop uses for learned agents, so every policy is judged by the same code.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from safelane.core.definitions import EGO_V, N_ACTIONS, Action
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import (
    front_ttc,
    predict_constant_speed,
    safe_action_by_ttc,
    static_violation,
)


class Policy(Protocol):
    """Anything that maps a batch of observations to actions ``(B,)`` in 0..7.

    ``obs`` are the agent's normalized observations ``(B, 20) float32`` and ``states`` the matching
    physical affordance indicators; a policy uses whichever it needs.
    """

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Actions for a batch."""
        ...


class RandomPolicy:
    """Uniformly random actions from a seeded generator."""

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """One uniform action per state."""
        return self._rng.integers(0, N_ACTIONS, size=len(states), dtype=np.int64)


class RulePolicy:
    """Keep the lane; brake when the static rule says so, otherwise cruise toward top speed.

    Each step it predicts the next state with traffic at constant speed (as the handcrafted module
    does). If maintaining would violate the rule, it brakes: hard when the time to collision is at
    most T_hb, normally otherwise (unlike the seed's a_safe table, which maintains above T_b and so
    lets a lane-keeping car tailgate at equal speed below d_min). Otherwise it accelerates when that
    keeps the rule satisfied and the ego is below its top speed, and maintains speed if not.
    """

    def __init__(self, config: HighwayConfig | None = None) -> None:
        self.config = config if config is not None else HighwayConfig()

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Rule actions for a batch of physical states."""
        cfg = self.config
        states = np.asarray(states, dtype=np.float64)
        n = len(states)
        maintain = np.full(n, int(Action.MAINTAIN), dtype=np.int64)
        accelerate = np.full(n, int(Action.ACCELERATE), dtype=np.int64)
        unsafe = static_violation(predict_constant_speed(states, maintain, cfg), cfg)
        accel_ok = ~static_violation(predict_constant_speed(states, accelerate, cfg), cfg)
        below_top = states[:, EGO_V] < cfg.ego_speed_max_mps
        cruise = np.where(accel_ok & below_top, accelerate, maintain)
        by_ttc = safe_action_by_ttc(front_ttc(states, cfg), cfg.rule)
        brake = np.where(by_ttc == int(Action.HARD_BRAKE), by_ttc, int(Action.BRAKE))
        return np.where(unsafe, brake, cruise)


def make_policy(name: str, config: HighwayConfig, seed: int = 0) -> Policy:
    """Build a scripted policy by name (``random`` or ``rule``)."""
    from safelane.core.errors import ConfigError

    if name == "random":
        return RandomPolicy(seed)
    if name == "rule":
        return RulePolicy(config)
    raise ConfigError(f"unknown policy {name!r} (choose random or rule)")
