"""Safety modules (docs/agent.md): small objects with a pre-action and a post-action check.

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

from safelane.core.definitions import LATERAL_DIRECTION, LONGITUDINAL_KIND, N_ACTIONS, Action
from safelane.rl.highway import safety_rule as rule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.kernel import as_record_array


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
    penalty: np.ndarray | None = None
    """R per row (a violation's reward is at most ``-penalty``); None means the module's own R."""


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

    def arrays(self) -> dict[str, np.ndarray]:
        """The module's state for a checkpoint (empty for a module without history)."""
        ...

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`arrays` output."""
        ...


class PreActionParams(NamedTuple):
    """The config values the compiled pre-action check reads, by name (built by :meth:`from_config`).

    The check takes the tuple as a one-row structured array
    (:func:`~safelane.rl.highway.kernel.as_record_array`) and reads ``p.<field>``.
    """

    sensing_range_m: float
    """Slots at or beyond this distance are empty (the sentinel) [m]."""
    front_time_s: float
    """T_min of the rule for a front vehicle [s]."""
    front_gap_m: float
    """d_min of the rule for a front vehicle [m]."""
    rear_time_s: float
    """T_min of the rule for a rear vehicle in a target lane [s]."""
    rear_gap_m: float
    """d_min of the rule for a rear vehicle in a target lane [m]."""
    dt_s: float
    """Step of the one-step constant-speed prediction [s]."""
    ego_speed_min_mps: float
    """Lower clip of the predicted ego speed [m/s]."""
    ego_speed_max_mps: float
    """Upper clip of the predicted ego speed [m/s]."""
    accel_mps2: float
    """Ego acceleration of the accelerate actions [m/s^2]."""
    brake_mps2: float
    """Ego deceleration of the brake actions [m/s^2]."""
    hard_brake_mps2: float
    """Ego deceleration of the hard-brake action [m/s^2]."""
    collision_length_m: float
    """Centre distance at which the time to collision ends [m]."""
    hard_brake_ttc_s: float
    """T_hb: a time to collision at or below this selects hard braking [s]."""
    brake_ttc_s: float
    """T_b: a time to collision in (T_hb, T_b] selects braking [s]."""

    @classmethod
    def from_config(cls, cfg: HighwayConfig) -> PreActionParams:
        """The pre-action check's parameters of ``cfg`` (the only place they are mapped)."""
        r = cfg.rule
        return cls(
            sensing_range_m=cfg.sensing_range_m,
            front_time_s=r.front_time_s,
            front_gap_m=r.front_gap_m,
            rear_time_s=r.rear_time_s,
            rear_gap_m=r.rear_gap_m,
            dt_s=cfg.dt_s,
            ego_speed_min_mps=cfg.ego_speed_min_mps,
            ego_speed_max_mps=cfg.ego_speed_max_mps,
            accel_mps2=cfg.accel_mps2,
            brake_mps2=cfg.brake_mps2,
            hard_brake_mps2=cfg.hard_brake_mps2,
            collision_length_m=cfg.collision_length_m,
            hard_brake_ttc_s=r.hard_brake_ttc_s,
            brake_ttc_s=r.brake_ttc_s,
        )


class HandcraftedSafety:
    """The handcrafted module: the static rule on a one-step constant-speed prediction.

    Pre-action, the chosen action's outcome is predicted with traffic at constant speed; it is
    unsafe when the rule fails for the front vehicle in the ego lane or, for a lateral action, for the
    front or rear vehicle of the target lane. The replacement is chosen by time to collision
    (the paper's a_safe). Post-action, the rule on the observed next state or a collision is a violation.

    Args:
        config: the highway (rule parameters, dynamics for the prediction).
        penalty: R_handcraft (0: a shield that only replaces, as in evaluation).
    """

    name = "handcrafted"

    def __init__(self, config: HighwayConfig, penalty: float = 0.0) -> None:
        self.config = config
        self.penalty = float(penalty)
        self.check_params = PreActionParams.from_config(config)
        self._params = as_record_array(self.check_params)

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

    def arrays(self) -> dict[str, np.ndarray]:
        """No state to checkpoint."""
        return {}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Nothing to restore."""


def allowed_actions(module: SafetyModule | None, states: np.ndarray) -> np.ndarray:
    """``(n, 8)``: the actions ``module``'s pre-action check lets through in ``states`` (all without one).

    One batched check of every (state, action) pair.
    """
    n = len(states)
    if module is None:
        return np.ones((n, N_ACTIONS), dtype=bool)
    verdict = module.pre_action(np.repeat(states, N_ACTIONS, axis=0),
                                np.tile(np.arange(N_ACTIONS, dtype=np.int64), n))
    return ~np.asarray(verdict.unsafe).reshape(n, N_ACTIONS)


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
    if abs(dx) >= p.sensing_range_m:  # empty slot: the sentinel stays where it is
        return np.inf
    dx_next, dv_next = dx + dv * p.dt_s, dv + dv_shift
    if abs(dx_next) >= p.sensing_range_m:  # the vehicle leaves the sensing range
        return np.inf
    if slot < 3:
        return _front(dx_next, dv_next, p.front_time_s, p.front_gap_m)
    return _rear(dx_next, dv_next, p.rear_time_s, p.rear_gap_m)


@nb.njit(cache=True)
def _pre_action(states, actions, params, unsafe, replacement, margin):
    p = params[0]  # PreActionParams.from_config, as a one-row structured array
    for b in range(states.shape[0]):
        s, a = states[b], actions[b]
        kind, lat = _KIND[a], _LAT[a]
        acc = 0.0 if kind == 0 else (
            p.accel_mps2 if kind == 1 else (-p.brake_mps2 if kind == 2 else -p.hard_brake_mps2))
        v_new = min(max(s[1] + acc * p.dt_s, p.ego_speed_min_mps), p.ego_speed_max_mps)
        shift = s[1] - v_new
        m = _slot_margin(s, 1, shift, p)
        if lat == 1:
            m = min(m, min(_slot_margin(s, 0, shift, p), _slot_margin(s, 3, shift, p)))
        elif lat == -1:
            m = min(m, min(_slot_margin(s, 2, shift, p), _slot_margin(s, 5, shift, p)))
        ttc = np.inf
        if s[5] < p.sensing_range_m and -s[6] > 0:
            ttc = max(s[5] - p.collision_length_m, 0.0) / -s[6]
        r = Action.MAINTAIN
        if ttc <= p.hard_brake_ttc_s:
            r = Action.HARD_BRAKE
        elif ttc <= p.brake_ttc_s:
            r = Action.BRAKE
        margin[b] = m
        replacement[b] = r
        unsafe[b] = m <= 0.0 and r != a
