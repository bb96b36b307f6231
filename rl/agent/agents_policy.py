"""The greedy policies of agents trained in lockstep, as one policy of their environments.

In lockstep training environment ``e`` is driven by agent ``e``. The simulator oracle's copies of
``e`` (the oracle signal, a predictive shield with an oracle source) must roll agent ``e``'s policy,
and a predictive shield breaks ties by agent ``e``'s Q-values: :class:`AgentsPolicy` serves both.
"""

from __future__ import annotations

import numpy as np

from safelane.core.definitions import N_ACTIONS


class AgentsPolicy:
    """The current greedy policies of agents trained in lockstep, environment ``e`` driven by agent ``e``.

    The oracle binds it to its copies (:meth:`for_rows`); :meth:`q` gives a predictive shield the Q-values
    of the agent of each environment.

    Args:
        agents: the ``AgentBatch`` (its ``theta`` is read at every call: the policies as they learn).
    """

    def __init__(self, agents) -> None:
        self.agents = agents

    def for_rows(self, rows: np.ndarray) -> _BoundPolicy:
        """The policy of copies whose environments are ``rows``."""
        return _BoundPolicy(self, np.asarray(rows, dtype=np.int64))

    def q(self, obs: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Q-values ``(n, 8)`` of observations ``(n, 20)``, row ``i`` by the agent of ``rows[i]``."""
        from safelane.rl.agent.qnet import q_values

        obs = np.asarray(obs, dtype=np.float32)
        out = np.empty((len(obs), N_ACTIONS), dtype=np.float32)
        theta = self.agents.theta
        for a in np.unique(rows):
            mine = rows == a
            out[mine] = q_values(theta[a:a + 1], obs[mine][None])[0]
        return out


class _BoundPolicy:
    def __init__(self, agents: AgentsPolicy, rows: np.ndarray) -> None:
        self.agents, self.rows = agents, rows

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        return self.agents.q(obs, self.rows).argmax(axis=1)
