"""The PID Lagrangian multiplier of the ``lagrangian`` variant (Stooke et al. 2020, as in OmniSafe).

A constrained learner maximises the return subject to ``E[episodic cost] <= cost_limit``. The
Lagrangian relaxation trains DDQN on ``r - lambda * c`` (the buffers keep ``r`` and ``c`` apart, so
every update uses the current ``lambda``) and moves ``lambda`` after each episode with a PID
controller on the constraint violation ``J_c - cost_limit``, exactly OmniSafe's ``PIDLagrangian``
(``sum_norm`` off: the penalty is not renormalised by ``1 + lambda``)::

    delta   = J_c - cost_limit
    I       = max(0, I + ki * delta)
    P       = alpha_p * P + (1 - alpha_p) * delta
    D_cost  = alpha_d * D_cost + (1 - alpha_d) * J_c
    D       = max(0, D_cost - D_cost[d_delay updates ago])
    lambda  = min(max(0, kp * P + I + kd * D), lambda_max)

With ``kp = kd = 0`` it is plain dual (sub)gradient ascent, ``lambda += ki (J_c - limit)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from safelane.core.errors import ConfigError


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


class PIDLagrangian:
    """One multiplier per agent, updated independently (agents without the constraint keep 0).

    Args:
        n_agents: number of agents.
        config: the constraint and gains.
        constrained: which agents have the constraint (the others' lambda stays 0).
    """

    STATE_ARRAYS = ("multiplier", "integral", "delta_p", "cost_d", "cost_history", "updates")
    """Arrays checkpointed with the agents."""

    def __init__(self, n_agents: int, config: LagrangianConfig, constrained: np.ndarray) -> None:
        self.config = config
        self.constrained = np.asarray(constrained, dtype=bool).copy()
        init = np.where(self.constrained, config.multiplier_init, 0.0)
        self.multiplier = init.astype(np.float64)
        self.integral = init.astype(np.float64)
        self.delta_p = np.zeros(n_agents)
        self.cost_d = np.zeros(n_agents)
        self.cost_history = np.zeros((n_agents, config.d_delay))
        self.updates = np.zeros(n_agents, dtype=np.int64)

    def update(self, mask: np.ndarray, episodic_cost: np.ndarray) -> None:
        """One PID step for the constrained agents in ``mask`` with their last episode's cost."""
        c = self.config
        m = np.asarray(mask, dtype=bool) & self.constrained
        if not m.any():
            return
        cost = np.asarray(episodic_cost, dtype=np.float64)
        delta = cost - c.cost_limit
        self.integral = np.where(m, np.maximum(0.0, self.integral + c.ki * delta), self.integral)
        self.delta_p = np.where(m, c.p_ema_alpha * self.delta_p + (1 - c.p_ema_alpha) * delta, self.delta_p)
        self.cost_d = np.where(m, c.d_ema_alpha * self.cost_d + (1 - c.d_ema_alpha) * cost, self.cost_d)
        rows = np.flatnonzero(m)
        # OmniSafe's deque of the smoothed costs (maxlen d_delay, starting as [0.0]): its oldest entry
        # is 0 for the first d_delay updates, then the one written d_delay - 1 updates before
        slot = self.updates[rows] % c.d_delay
        old = np.where(self.updates[rows] < c.d_delay, 0.0, self.cost_history[rows, slot])
        derivative = np.maximum(0.0, self.cost_d[rows] - old)
        self.cost_history[rows, slot] = self.cost_d[rows]
        self.updates[rows] += 1
        raw = c.kp * self.delta_p[rows] + self.integral[rows] + c.kd * derivative
        self.multiplier[rows] = np.clip(raw, 0.0, c.multiplier_max)

    def arrays(self) -> dict[str, np.ndarray]:
        """The state arrays (views), for a checkpoint."""
        return {name: getattr(self, name) for name in self.STATE_ARRAYS}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`arrays` output (shapes must match)."""
        for name in self.STATE_ARRAYS:
            current = getattr(self, name)
            if arrays[name].shape != current.shape:
                raise ConfigError(f"lagrangian array {name!r} has shape {arrays[name].shape}, "
                                  f"expected {current.shape}")
            current[...] = arrays[name]
