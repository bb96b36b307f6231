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

:func:`load_learned_safety` builds the module from a frozen artifact (or a user's own predictor,
held to :class:`KStepPredictor` by :class:`CheckedPredictor`).
"""

from __future__ import annotations

import os
from typing import Any, Protocol, runtime_checkable

import numpy as np

from safelane.core.checks import is_object_spec
from safelane.core.definitions import STATE_DIM
from safelane.core.errors import ConfigError, UserCodeError
from safelane.core.plugins import as_array, guarded, load_object, made_from, source_sha256
from safelane.predictor.artifact import FrozenPredictor, environment_expectations
from safelane.predictor.config import MAX_STEPS
from safelane.rl.agent.config import LearnedSafetyConfig
from safelane.rl.agent.safety import PostActionVerdict, PreActionVerdict
from safelane.rl.highway import safety_rule as rule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states
from safelane.shield.sources.user import bounded_steps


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
        elif getattr(self.predictor, "has_action_risk", False):  # the executed action's column
            predicted = self.predictor.predict(self.states, self.actions)
            every = self.predictor.predict_action_risk(self.states, self.actions)
            self.last_risk = every[np.arange(len(every)), self.actions[:, -1]]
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


class CheckedPredictor:
    """A user's k-step predictor held to :class:`KStepPredictor`.

    Its ``metadata`` must give ``history`` and ``horizon`` (positive integers); each ``predict`` must
    return finite ``(n, horizon, 20)`` states. ``sha256`` is its source file's, what a run records as
    ``predictor_sha256``.

    Args:
        spec: its ``module:attribute``.
        predictor: the object with ``predict(states, actions)`` and ``metadata``.
        sha256: its source's digest.
    """

    def __init__(self, spec: str, predictor: Any, sha256: str | None) -> None:
        meta = getattr(predictor, "metadata", None)
        ok = isinstance(meta, dict) and all(bounded_steps(meta.get(k)) for k in ("history", "horizon"))
        if not ok:
            raise ConfigError(f"predictor {spec} needs metadata with integers 'history' and 'horizon' in "
                              f"1..{MAX_STEPS}, got {_steps_of(meta)}")
        self.spec, self.predictor, self.sha256, self.path = spec, predictor, sha256, spec
        self.metadata = {"history": meta["history"], "horizon": meta["horizon"], "source": spec}

    def predict(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The predictor's ``(n, k, 20)`` states, checked."""
        out = guarded(f"predictor {self.spec}", self.predictor.predict, states, actions,
                      convert=as_array(np.float32))
        want = (len(states), self.metadata["horizon"], states.shape[-1])
        if out.shape != want or not np.isfinite(out).all():
            raise UserCodeError(f"predictor {self.spec} must return finite states of shape {want}, "
                                f"got shape {out.shape}")
        return out


def _steps_of(meta: Any) -> str:
    if not isinstance(meta, dict):
        return f"metadata {type(meta).__name__}"
    return ", ".join(f"{k} {meta.get(k)!r}" for k in ("history", "horizon"))


def user_predictor(spec: str, highway: HighwayConfig) -> CheckedPredictor:
    """A user's k-step predictor (``predict(states, actions)`` and ``metadata``), checked."""
    obj = load_object(spec, "predictor")
    made = made_from(spec, "predictor", obj, "predict", highway, "predict(states, actions)")
    return CheckedPredictor(spec, made, source_sha256(obj))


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
    """The given threshold, else the one the artifact records; refused without a risk head.

    With a per-action head (preferred where the artifact has both) the executed action's risk is the
    signal, and the recorded threshold is the per-action head's.
    """
    if not (predictor.has_risk_head or predictor.has_action_risk):
        raise ConfigError(f"{predictor.path}: the risk signal needs a predictor with a risk head "
                          "(fit-rnn --risk-head or --per-action-risk)")
    if learned.risk_threshold is not None:
        return learned.risk_threshold
    recorded = predictor.action_risk_threshold if predictor.has_action_risk else predictor.risk_threshold
    if recorded is None or recorded.get("threshold") is None:
        why = "records no risk threshold" if recorded is None else \
            f"records none (no threshold reached precision {recorded['precision_target']} on validation)"
        raise ConfigError(f"{predictor.path} {why}; pass --risk-threshold")
    return float(recorded["threshold"])
