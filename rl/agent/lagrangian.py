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

import numpy as np

from safelane.core.errors import ConfigError
from safelane.rl.agent.config import LagrangianConfig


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
