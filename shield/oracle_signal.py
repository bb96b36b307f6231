"""The paper's learned module with a perfect predictor: the simulator oracle's probability as the signal.

``train-agent --safety both --learned-signal oracle:N`` runs Algorithm 1 unchanged but for where the
"predicted violation" comes from: before each step, every agent's environment is cloned into N copies
that execute the action about to be executed and then roll the agent's *current* greedy policy behind
the handcrafted shield for k - 1 steps (:class:`~safelane.shield.sources.oracle.OracleRisk`). A transition
whose ``P(violation or collision within k)`` is at or above the threshold is stored as a ``-R_dynamic``
sample in the collision buffer, beside its normal route, as the learned module does with a predictor's
flag (:class:`~safelane.shield.learned.LearnedSafety`). It is the ceiling of the training-time
mechanism: no predictor of the indicators can flag better.

The copies roll greedy actions (no exploration), so the estimate is the probability under the policy
being learned, not under the exploring one.
"""

from __future__ import annotations

import numpy as np

from safelane.core.errors import ConfigError
from safelane.rl.agent.agents_policy import AgentsPolicy
from safelane.rl.agent.safety import PostActionVerdict, SafetyModule
from safelane.rl.highway.sim import HighwaySim
from safelane.shield.query import EpisodeClock
from safelane.shield.sources.oracle import OracleRisk


class OracleSignal:
    """Flag a transition when the oracle's ``P(violation within k)`` of its action is at or above τ.

    Args:
        samples: N, copies per environment.
        horizon: k.
        threshold: τ.
        penalty: R_dynamic.
        num_envs: environments (one per agent).
        shield: the handcrafted module the copies' behaviour runs behind.
        seed: seeds the copies' streams.
    """

    name = "dynamic"

    def __init__(self, samples: int, horizon: int, threshold: float, penalty: float, num_envs: int,
                 shield: SafetyModule, seed: int = 0) -> None:
        if not penalty >= 0:
            raise ConfigError(f"the dynamic penalty must be >= 0, got {penalty}")
        self.samples, self.horizon, self.threshold = int(samples), int(horizon), float(threshold)
        self.penalty, self.shield, self.seed = float(penalty), shield, int(seed)
        self.sim: HighwaySim | None = None
        self.source: OracleRisk | None = None
        self.clock = EpisodeClock(num_envs)
        self.last_risk = np.zeros(num_envs)
        """``P(violation within k)`` of the last transitions' actions."""

    def attach(self, sim: HighwaySim, seeds: np.ndarray, agents=None) -> None:
        """Run beside the trainer's ``sim``; ``agents`` (an ``AgentBatch``) gives the copies' policy."""
        if agents is None:
            raise ConfigError("the oracle signal needs the agents being trained (it runs inside train-agent)")
        self.sim = sim
        self.clock.attach(seeds)
        self.source = OracleRisk(AgentsPolicy(agents), self.samples, self.horizon, self.seed, self.shield)

    def pre_action(self, states: np.ndarray, actions: np.ndarray) -> None:
        """Estimate the risk of the actions about to be executed (from the simulator before the step)."""
        if self.source is None:
            raise ConfigError("the oracle signal is not attached to a simulator")
        n = len(actions)
        windows = np.asarray(states, np.float32)[:, None]   # the oracle reads the simulator, not these
        query = self.clock.query(windows, np.zeros((n, 1), np.int64), self.sim)
        self.last_risk = self.source.risk(query, np.asarray(actions, np.int64)[:, None])[:, 0]
        return None

    def post_action(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
                    collisions: np.ndarray) -> PostActionVerdict:
        """A violation where the estimate was at or above the threshold (not exclusive)."""
        self.clock.tick()
        margin = np.where(self.last_risk >= self.threshold, -1.0, 1.0)
        return PostActionVerdict(self.last_risk >= self.threshold, margin, None, exclusive=False)

    def episode_start(self, mask: np.ndarray) -> None:
        """Environments in ``mask`` start their next episode (its key)."""
        self.clock.start(mask)

    def arrays(self) -> dict[str, np.ndarray]:
        """The episode counters (for a checkpoint)."""
        return self.clock.arrays()

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`arrays` output."""
        self.clock.load(arrays)
