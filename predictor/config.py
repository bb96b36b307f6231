"""The predictor's architecture config: light to import (no torch), so options and checks need no model."""

from __future__ import annotations

from dataclasses import dataclass

MAX_HIDDEN = 4096
"""Most hidden units per layer (a bound checked before anything is allocated)."""
MAX_LAYERS = 16
"""Most stacked recurrent layers."""
MAX_STEPS = 200
"""Most history or horizon steps: a window never crosses an episode, and episodes are 200 steps."""
MAX_MODES = 16
"""Most future trajectories of a multi-modal head."""


@dataclass(frozen=True)
class PredictorConfig:
    """Architecture of the predictor."""

    cell: str = "gru"
    """Recurrent cell: ``gru`` or ``lstm``."""
    hidden: int = 64
    """Hidden units per layer."""
    layers: int = 1
    """Stacked recurrent layers."""
    history: int = 10
    """History steps h fed to the encoder."""
    horizon: int = 5
    """Future steps k predicted."""
    risk_head: bool = False
    """Also output ``P(rule violation at step j)`` (j = 1..k) and ``P(violation within k)`` from the
    encoder's last state: a second linear head, trained on the true future labels (``fit-rnn
    --risk-head``)."""
    modes: int = 1
    """Future trajectories K: with K > 1 the head outputs K residual trajectories, a probability per
    trajectory and a per-step Laplace scale of the gap features (``fit-rnn --modes``); the point
    prediction is the most probable trajectory."""
    per_action_risk: bool = False
    """Also output, from one encoding of the history without the current action, every candidate
    action's ``P(violation or collision within k)`` (a head of 8 logits; ``fit-rnn --per-action-risk``):
    what a shield ranks its alternatives by, in one forward pass per step."""

    def __post_init__(self) -> None:
        from safelane.core.errors import ConfigError

        if self.cell not in ("gru", "lstm"):
            raise ConfigError(f"cell must be gru or lstm, got {self.cell!r}")
        for name, most in (("hidden", MAX_HIDDEN), ("layers", MAX_LAYERS), ("history", MAX_STEPS),
                           ("horizon", MAX_STEPS), ("modes", MAX_MODES)):
            if not 1 <= getattr(self, name) <= most:
                raise ConfigError(f"{name} must be in 1..{most}, got {getattr(self, name)}")
