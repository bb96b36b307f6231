"""Safety modules (DESIGN.md section 3): small objects with a pre-action and a post-action check.

A module answers two questions of the training loop and returns typed verdicts; the loop applies
every module the same way, so the dynamically-learned module of a later stage plugs in beside the
handcrafted one without changing it.

- :meth:`SafetyModule.pre_action`: is the chosen action safe? If not, the unsafe pair is stored as a
  terminal ``-R`` sample in the collision buffer and the replacement is executed.
- :meth:`SafetyModule.post_action`: did the transition violate the module's rule? If so its reward
  becomes ``-R`` (at most; a collision keeps its larger penalty) and it goes to the collision buffer,
  instead of (``exclusive``) or in addition to the safe buffer.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from .config import HighwayConfig
from .safety_rule import action_margin, front_ttc, predict_constant_speed, safe_action_by_ttc, static_margin


class PreActionVerdict(NamedTuple):
    """A module's judgement of the chosen actions, one row per environment."""

    unsafe: np.ndarray
    """The chosen action fails the check (and the replacement differs from it)."""
    replacement: np.ndarray
    """Action to execute instead where ``unsafe``."""
    margin_m: np.ndarray
    """Rule margin of the chosen action's predicted outcome (<= 0 fails) [m]."""


class PostActionVerdict(NamedTuple):
    """A module's judgement of the transitions just taken."""

    violation: np.ndarray
    """The transition violates the module's rule."""
    margin_m: np.ndarray
    """The margin behind the verdict (-inf for a collision) [m]."""
    next_obs: np.ndarray | None
    """Next observation to store with the collision sample; None means the observed one."""
    exclusive: bool
    """True: a violating transition goes to the collision buffer instead of the safe buffer."""


class SafetyModule(Protocol):
    """What the training loop needs from a safety module."""

    name: str
    """Short name used in logs (``overrides_<name>``, ``violations_<name>``)."""
    penalty: float
    """R of the module: a violation's reward is at most -penalty."""

    def pre_action(self, states: np.ndarray, actions: np.ndarray) -> PreActionVerdict | None:
        """Check the chosen actions in physical states ``(B, 20)``; None if the module has no check."""
        ...

    def post_action(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
                    collisions: np.ndarray) -> PostActionVerdict | None:
        """Judge the transitions ``(s, a, s')``; None if the module has no such check."""
        ...

    def episode_start(self, mask: np.ndarray) -> None:
        """Environments in ``mask`` begin a new episode (modules with history reset it)."""
        ...


class HandcraftedSafety:
    """The handcrafted module: the static rule on a one-step constant-speed prediction.

    Pre-action, the chosen action's outcome is predicted with traffic at constant speed; it is
    unsafe when the rule fails for the front vehicle in the ego lane or, for a lateral action, for the
    front or rear vehicle of the target lane. The replacement is chosen by time to collision
    (seed eq. a_safe). Post-action, the rule on the observed next state or a collision is a violation.

    Args:
        config: the highway (rule parameters, dynamics for the prediction).
        penalty: R_handcraft.
    """

    name = "handcrafted"

    def __init__(self, config: HighwayConfig, penalty: float) -> None:
        self.config = config
        self.penalty = float(penalty)

    def pre_action(self, states: np.ndarray, actions: np.ndarray) -> PreActionVerdict:
        """Unsafe where the predicted outcome fails the rule and the TTC action differs."""
        outcome = predict_constant_speed(states, actions, self.config)
        margin = action_margin(outcome, actions, self.config)
        replacement = safe_action_by_ttc(front_ttc(states, self.config), self.config.rule)
        unsafe = (margin <= 0.0) & (replacement != actions)
        return PreActionVerdict(unsafe, replacement, margin)

    def post_action(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
                    collisions: np.ndarray) -> PostActionVerdict:
        """A static violation: the rule fails in s' or the ego collided."""
        margin = np.where(collisions, -np.inf, static_margin(next_states, self.config))
        return PostActionVerdict(margin <= 0.0, margin, None, exclusive=True)

    def episode_start(self, mask: np.ndarray) -> None:
        """The handcrafted module keeps no history."""
