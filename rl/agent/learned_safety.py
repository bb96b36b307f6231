"""The dynamically-learned safety module (the paper's Algorithm 1, lines 14-17; docs/agent.md).

After each transition, a frozen k-step predictor looks ahead from the last h (state, action) pairs
of every environment (the current pair included) and predicts ``ŝ_{t+1..t+k}`` for all of them in one
batched call. If the static rule fails in any predicted state, the transition is a violation: it is
stored as ``(s_t, a_t, ŝ_{t+1}, -R_dynamic)`` in the collision buffer, in addition to its normal
route (the module is not exclusive), so the agent is punished for a violation *before* it happens.

With the risk signal (:class:`LearnedSafetyConfig`), a transition is a violation when the predictor's
risk head puts ``P(violation within k)`` at or above a threshold instead, and its penalty may scale
with that probability; ``ŝ_{t+1}`` still comes from the point prediction of the same encoding.

History padding: at an episode's start fewer than h pairs exist; the missing older pairs are copies
of the episode's first (state, action), i.e. the ego is taken to have been in that situation for the
whole history. The predictor's residual base (constant relative velocity from the last state) does
not depend on the padding, only the learned correction does.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from safelane.core.definitions import STATE_DIM
from safelane.core.errors import ConfigError
from safelane.rl.agent.safety import PostActionVerdict, PreActionVerdict
from safelane.rl.highway import safety_rule as rule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states


class KStepPredictor(Protocol):
    """What the module needs from a predictor (``FrozenPredictor`` is one)."""

    metadata: dict[str, Any]
    """Must hold ``history`` and ``horizon``."""

    def predict(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, k, STATE_DIM)`` physical states for ``states (n, h, STATE_DIM)`` and ``actions (n, h)``."""
        ...


@runtime_checkable
class RiskPredictor(KStepPredictor, Protocol):
    """A predictor with a risk head (``FrozenPredictor`` of a ``fit-rnn --risk-head`` fit)."""

    def predict_with_risk(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ``(n, k, STATE_DIM)`` states and the ``(n, k + 1)`` risk probabilities of the windows."""
        ...


class LearnedSafety:
    """Punish predicted rule violations within the predictor's horizon.

    Args:
        predictor: the frozen k-step predictor.
        config: the highway (rule parameters, observation scaling).
        penalty: R_dynamic.
        num_envs: environments (one history each).
        risk_threshold: flag by the risk head's ``P(violation within k) >= risk_threshold`` instead of
            the point prediction's margin (the predictor must be a :class:`RiskPredictor`).
        proportional: with ``risk_threshold``, penalize a flagged step by ``penalty * P``.
    """

    name = "dynamic"

    def __init__(self, predictor: KStepPredictor, config: HighwayConfig, penalty: float, num_envs: int,
                 risk_threshold: float | None = None, proportional: bool = False) -> None:
        if not penalty >= 0:
            raise ConfigError(f"the dynamic penalty must be >= 0, got {penalty}")
        if risk_threshold is not None and not isinstance(predictor, RiskPredictor):
            raise ConfigError("the risk signal needs a predictor with a risk head")
        if proportional and risk_threshold is None:
            raise ConfigError("a proportional penalty needs the risk signal (a risk threshold)")
        self.predictor, self.config, self.penalty = predictor, config, float(penalty)
        self.risk_threshold, self.proportional = risk_threshold, proportional
        self.last_risk: np.ndarray | None = None
        """``P(violation within k)`` of the last transitions (risk signal only)."""
        self.history = int(predictor.metadata["history"])
        self.horizon = int(predictor.metadata["horizon"])
        self.states = np.zeros((num_envs, self.history, STATE_DIM), dtype=np.float32)
        self.actions = np.zeros((num_envs, self.history), dtype=np.int64)
        self.filled = np.zeros(num_envs, dtype=np.int64)
        """Pairs seen in the current episode (capped at h)."""
        self.last_prediction: np.ndarray | None = None

    def pre_action(self, states: np.ndarray, actions: np.ndarray) -> PreActionVerdict | None:
        """The learned module only judges transitions (no shield)."""
        return None

    def post_action(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
                    collisions: np.ndarray) -> PostActionVerdict:
        """Append ``(s_t, a_t)`` to every history, predict k steps, and flag predicted violations."""
        self._push(states, actions)
        if self.risk_threshold is None:
            predicted = self.predictor.predict(self.states, self.actions)            # (B, k, 20)
        else:
            predicted, risk = self.predictor.predict_with_risk(self.states, self.actions)
            self.last_risk = risk[:, -1]
        self.last_prediction = predicted
        margin = rule.static_margin(predicted.astype(np.float64), self.config).min(axis=1)
        next_obs = normalize_states(predicted[:, 0], self.config).astype(np.float32)
        if self.risk_threshold is None:
            return PostActionVerdict(margin <= 0.0, margin, next_obs, exclusive=False)
        penalty = (self.penalty * self.last_risk).astype(np.float32) if self.proportional else None
        return PostActionVerdict(self.last_risk >= self.risk_threshold, margin, next_obs, exclusive=False,
                                 penalty=penalty)

    def episode_start(self, mask: np.ndarray) -> None:
        """Environments in ``mask`` start over with an empty history."""
        self.filled[np.asarray(mask, dtype=bool)] = 0

    def _push(self, states: np.ndarray, actions: np.ndarray) -> None:
        fresh = self.filled == 0
        self.states[:, :-1] = self.states[:, 1:]
        self.actions[:, :-1] = self.actions[:, 1:]
        self.states[:, -1] = states
        self.actions[:, -1] = actions
        if fresh.any():  # a new episode: pad the whole history with its first pair
            self.states[fresh] = np.asarray(states, dtype=np.float32)[fresh, None, :]
            self.actions[fresh] = np.asarray(actions)[fresh, None]
        self.filled = np.minimum(self.filled + 1, self.history)

    def arrays(self) -> dict[str, np.ndarray]:
        """The histories (for a checkpoint)."""
        return {"states": self.states.copy(), "actions": self.actions.copy(), "filled": self.filled.copy()}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`arrays` output."""
        for key in ("states", "actions", "filled"):
            getattr(self, key)[...] = arrays[key]
