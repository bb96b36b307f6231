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

import numba as nb
import numpy as np

from safelane.core.definitions import LATERAL_DIRECTION, LONGITUDINAL_KIND, Action
from safelane.rl.highway import safety_rule as rule
from safelane.rl.highway.config import HighwayConfig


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
        r = config.rule
        self._params = np.array([
            config.sensing_range_m, r.front_time_s, r.front_gap_m, r.rear_time_s, r.rear_gap_m,
            config.dt_s, config.lateral_step_m, config.road_max_y_m, config.ego_speed_min_mps,
            config.ego_speed_max_mps, config.accel_mps2, config.brake_mps2, config.hard_brake_mps2,
            config.collision_length_m, r.hard_brake_ttc_s, r.brake_ttc_s])

    def pre_action(self, states: np.ndarray, actions: np.ndarray) -> PreActionVerdict:
        """Unsafe where the predicted outcome fails the rule and the TTC action differs.

        This is :func:`reference_pre_action` compiled into one loop (it runs every training step);
        a test keeps the two equal.
        """
        states = np.ascontiguousarray(states, dtype=np.float64)
        actions = np.ascontiguousarray(actions, dtype=np.int64)
        n = len(actions)
        unsafe, replacement, margin = np.empty(n, np.bool_), np.empty(n, np.int64), np.empty(n)
        _pre_action(states, actions, self._params, unsafe, replacement, margin)
        return PreActionVerdict(unsafe, replacement, margin)

    def post_action(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
                    collisions: np.ndarray) -> PostActionVerdict:
        """A static violation: the rule fails in s' or the ego collided."""
        margin = np.where(collisions, -np.inf, rule.static_margin(next_states, self.config))
        return PostActionVerdict(margin <= 0.0, margin, None, exclusive=True)

    def episode_start(self, mask: np.ndarray) -> None:
        """The handcrafted module keeps no history."""


def reference_pre_action(states: np.ndarray, actions: np.ndarray, config: HighwayConfig) -> PreActionVerdict:
    """The handcrafted pre-action check written with the vectorized rule functions (the reference)."""
    outcome = rule.predict_constant_speed(states, actions, config)
    margin = rule.action_margin(outcome, actions, config)
    replacement = rule.safe_action_by_ttc(rule.front_ttc(states, config), config.rule)
    return PreActionVerdict((margin <= 0.0) & (replacement != actions), replacement, margin)


_LAT = np.asarray(LATERAL_DIRECTION, dtype=np.int64)
_KIND = np.asarray(LONGITUDINAL_KIND, dtype=np.int64)
_front = nb.njit(inline="always", cache=True)(rule.front_margin)
_rear = nb.njit(inline="always", cache=True)(rule.rear_margin)


@nb.njit(cache=True)
def _slot_margin(s, slot, dv_shift, p):
    """Rule margin of ``slot`` in the constant-speed one-step prediction of state row ``s``."""
    dx, dv = s[2 + 3 * slot], s[3 + 3 * slot]
    if abs(dx) >= p[0]:  # empty slot: the sentinel stays where it is
        return np.inf
    dx_next, dv_next = dx + dv * p[5], dv + dv_shift
    if abs(dx_next) >= p[0]:  # the vehicle leaves the sensing range
        return np.inf
    if slot < 3:
        return _front(dx_next, dv_next, p[1], p[2])
    return _rear(dx_next, dv_next, p[3], p[4])


@nb.njit(cache=True)
def _pre_action(states, actions, p, unsafe, replacement, margin):
    for b in range(states.shape[0]):
        s, a = states[b], actions[b]
        kind, lat = _KIND[a], _LAT[a]
        acc = 0.0 if kind == 0 else (p[10] if kind == 1 else (-p[11] if kind == 2 else -p[12]))
        v_new = min(max(s[1] + acc * p[5], p[8]), p[9])
        shift = s[1] - v_new
        m = _slot_margin(s, 1, shift, p)
        if lat == 1:
            m = min(m, min(_slot_margin(s, 0, shift, p), _slot_margin(s, 3, shift, p)))
        elif lat == -1:
            m = min(m, min(_slot_margin(s, 2, shift, p), _slot_margin(s, 5, shift, p)))
        ttc = np.inf
        if s[5] < p[0] and -s[6] > 0:
            ttc = max(s[5] - p[13], 0.0) / -s[6]
        r = Action.MAINTAIN
        if ttc <= p[14]:
            r = Action.HARD_BRAKE
        elif ttc <= p[15]:
            r = Action.BRAKE
        margin[b] = m
        replacement[b] = r
        unsafe[b] = m <= 0.0 and r != a
