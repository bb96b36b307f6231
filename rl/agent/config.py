"""The agent's typed configs and the records its trainer returns: light to import (numpy only).

The command line builds its options from these, so ``--help`` never loads numba's kernels or torch; the
modules that run them (:mod:`.ddqn`, :mod:`.trainer`, :mod:`safelane.shield.learned`, :mod:`.lagrangian`)
import them from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal, NamedTuple

from safelane.core.checks import MAX_BATCH, check_fields, check_range
from safelane.core.errors import ConfigError

VARIANTS = ("none", "handcrafted", "both", "lagrangian")
"""Safety variants: the paper's three (no module, the handcrafted module, handcrafted + learned) and
the constrained-RL baseline (a PID Lagrangian on the episodic cost, no shield)."""


SHIELDED_VARIANTS = ("handcrafted", "both")
"""Variants that run the handcrafted runtime shield (in training and evaluation)."""


@dataclass(frozen=True)
class SafetyConfig:
    """Penalties of the safety modules."""

    handcraft_penalty: float = 10.0
    """R_handcraft: reward of an unsafe action or a static violation (a collision keeps its -100)."""
    dynamic_penalty: float = 10.0
    """R_dynamic: reward of the extra collision-buffer sample of a predicted violation."""

    def __post_init__(self) -> None:
        for name in ("handcraft_penalty", "dynamic_penalty"):
            if not 0 <= getattr(self, name) < float("inf"):
                raise ConfigError(f"{name} must be finite and >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class AgentSpec:
    """One agent of a batch."""

    seed: int
    """Seeds the network, exploration, replay sampling and the agent's environment."""
    variant: str
    """One of :data:`VARIANTS`."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"unknown safety variant {self.variant!r} (choose {', '.join(VARIANTS)})")


class EpisodeLog(NamedTuple):
    """One finished training episode of one agent."""

    agent: int
    seed: int
    variant: str
    episode: int
    env_steps: int
    total_reward: float
    length: int
    collision: bool
    cost: float
    lagrange_multiplier: float
    overrides: dict[str, int]
    violations: dict[str, int]
    epsilon: float
    mean_loss: float


class EvalLog(NamedTuple):
    """Greedy evaluation of one agent on the fixed evaluation seeds."""

    agent: int
    seed: int
    variant: str
    episode: int
    mean_return: float
    collision_rate: float
    mean_speed_mps: float
    overrides_per_episode: float


@dataclass(frozen=True)
class DDQNConfig:
    """Hyperparameters of the DDQN learner (the paper's Table I where it gives them)."""

    gamma: float = 0.9
    """Discount factor (Table I)."""
    lr: float = 1e-3
    """Adam learning rate (Table I)."""
    batch_size: int = 32
    """Mini-batch size; with the safe/collision split, half comes from each buffer."""
    loss: str = "mse"
    """``mse``: the squared TD error of Algorithm 1; ``huber``: smooth L1 (as in SB3)."""
    buffer_size: int = 100_000
    """Capacity of the safe buffer (or the single uniform buffer of the ``none`` variant)."""
    collision_buffer_size: int = 20_000
    """Capacity of the collision buffer."""
    learning_starts: int = 1_000
    """Environment steps before the first gradient update."""
    train_every: int = 1
    """Environment steps per gradient update (1 = one update per step)."""
    target_sync_every: int = 1_000
    """Gradient updates between hard copies of the online network into the target network."""
    epsilon_start: float = 1.0
    """Exploration rate at the first step."""
    epsilon_end: float = 0.05
    """Exploration rate after the decay."""
    epsilon_decay_steps: int = 100_000
    """Environment steps of the linear decay from epsilon_start to epsilon_end (500 episodes)."""

    def __post_init__(self) -> None:
        check_range("gamma", self.gamma, at_least=0.0, below=1.0)
        check_range("lr", self.lr, above=0.0, at_most=1.0)

        check_range("batch_size", self.batch_size, at_least=2, at_most=MAX_BATCH)
        if self.loss not in ("mse", "huber"):
            raise ConfigError(f"loss must be mse or huber, got {self.loss!r}")
        check_fields(self, ("buffer_size", "collision_buffer_size", "train_every", "target_sync_every"),
                     at_least=1)
        if self.learning_starts < 0 or self.epsilon_decay_steps < 0:
            raise ConfigError("learning_starts and epsilon_decay_steps must be >= 0")
        if not (0 <= self.epsilon_end <= 1 and 0 <= self.epsilon_start <= 1):
            raise ConfigError("epsilon_start and epsilon_end must be in [0, 1]")


SIGNALS = ("point", "risk")
"""Learned signals from a predictor (besides ``oracle:N``)."""
MAX_SIGNAL_SAMPLES = 4096
"""Most oracle samples of the ``oracle:N`` signal."""
ORACLE_SIGNAL_THRESHOLD = 0.3
"""Flag threshold of the ``oracle:N`` signal when none is given."""


def oracle_samples(signal: str) -> int | None:
    """N of an ``oracle:N`` signal, else None.

    >>> oracle_samples("oracle:16"), oracle_samples("risk"), oracle_samples("oracle:0")
    (16, None, None)
    """
    prefix, _, value = str(signal).partition(":")
    if prefix != "oracle" or not value.isdigit() or not 1 <= int(value) <= MAX_SIGNAL_SAMPLES:
        return None
    return int(value)


RISK_PENALTIES = ("flat", "proportional")
"""How a risk-flagged step is penalized."""


@dataclass(frozen=True)
class LearnedSafetyConfig:
    """What the learned module flags and how it penalizes."""

    signal: str = "point"
    """point: the static rule fails in some predicted state (the paper's); risk: the risk head's
    ``P(violation within k)`` is at or above risk_threshold (needs a ``fit-rnn --risk-head`` predictor);
    oracle:N: the simulator oracle's probability with N samples instead of a predictor (the ceiling of
    the mechanism: a perfect predictor; its threshold is risk_threshold, 0.3 if none)."""
    risk_threshold: float | None = None
    """With signal risk or oracle:N: the flag threshold; none means the one the predictor records (chosen
    at fit time on the validation split for ``fit-rnn --risk-precision``), or 0.3 for the oracle."""
    risk_penalty: Literal["flat", "proportional"] = "flat"
    """With signal risk: a flagged step's penalty is R_dynamic (flat) or R_dynamic times
    ``P(violation within k)`` (proportional)."""
    horizon: int = 5
    """With signal oracle:N: k, the steps the oracle's copies look ahead (a predictor brings its own)."""

    def __post_init__(self) -> None:
        if self.signal not in SIGNALS and oracle_samples(self.signal) is None:
            raise ConfigError(f"learned signal must be one of {', '.join(SIGNALS)} or oracle:N "
                              f"(N samples in 1..{MAX_SIGNAL_SAMPLES}), got {self.signal!r}")
        if self.risk_penalty not in RISK_PENALTIES:
            raise ConfigError(f"risk_penalty must be one of {', '.join(RISK_PENALTIES)}, "
                              f"got {self.risk_penalty!r}")
        if self.risk_threshold is not None:
            check_range("risk_threshold", self.risk_threshold, at_least=0.0, at_most=1.0)
        if self.signal == "point" and (self.risk_threshold is not None or self.risk_penalty != "flat"):
            raise ConfigError("risk_threshold and risk_penalty are only used with learned signal 'risk'")
        if self.horizon != 5 and oracle_samples(self.signal) is None:
            raise ConfigError("horizon is only used with learned signal oracle:N (a predictor has its own)")
        check_range("horizon", self.horizon, at_least=1)
        if self.risk_penalty != "flat" and self.signal != "risk":
            raise ConfigError("risk_penalty proportional is only used with learned signal 'risk'")


@dataclass(frozen=True)
class LagrangianConfig:
    """The constraint and the PID gains of the multiplier (OmniSafe's defaults unless stated)."""

    cost_limit: float = 2.0
    """Allowed expected episodic cost: rule-violation steps per 200-step episode with the default
    ``highway.cost`` (OmniSafe's safety-gymnasium tasks allow 25 per 1,000 steps). 2 per episode is
    1 per 100 steps: about twice the rate of the paper's shielded agents and a fifth of the unshielded
    ``none`` agent's (0.54 and 5.3 per 100 steps in the 8-seed paper run, benchmarks/RESULTS.md)."""
    kp: float = 0.1
    """Proportional gain (on the smoothed violation)."""
    ki: float = 0.01
    """Integral gain (per episode)."""
    kd: float = 0.01
    """Derivative gain (on the rise of the smoothed cost)."""
    d_delay: int = 10
    """Updates between the smoothed costs the derivative compares."""
    p_ema_alpha: float = 0.95
    """Smoothing of the violation in the proportional term."""
    d_ema_alpha: float = 0.95
    """Smoothing of the cost in the derivative term."""
    multiplier_init: float = 0.001
    """lambda (and the integral) before the first update."""
    multiplier_max: float = 100.0
    """Upper clip of lambda."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value) or value < 0:
                raise ConfigError(f"lagrangian {f.name} must be finite and >= 0, got {value}")
        if self.d_delay < 1:
            raise ConfigError(f"lagrangian d_delay must be >= 1, got {self.d_delay}")
        for name in ("p_ema_alpha", "d_ema_alpha"):
            if getattr(self, name) >= 1:
                raise ConfigError(f"lagrangian {name} must be < 1, got {getattr(self, name)}")
