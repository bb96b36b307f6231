"""The simulator oracle as a risk source (``oracle:N``): the Bayes-optimal end of the curve.

The oracle clones each environment's full simulator state, applies every candidate and rolls the
behaviour policy k - 1 steps, N times with common random numbers (:class:`~safelane.rl.agent.oracle.Oracle`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from safelane.core.errors import ConfigError
from safelane.rl.agent.oracle import Oracle, candidate_risks
from safelane.rl.agent.safety import HandcraftedSafety, SafetyModule
from safelane.shield.query import RiskQuery

if TYPE_CHECKING:
    from safelane.rl.highway.policies import Policy
    from safelane.shield.query import SourceContext


class OracleRisk:
    """The simulator oracle with N samples: clone the full state, apply the candidate, roll k - 1 steps.

    Each candidate's copies share their random streams with the other candidates' (common random
    numbers: the candidates are compared on the same futures). Unlike the oracle columns of a
    dataset (:class:`~safelane.rl.agent.oracle.Oracle`, conditioned on the episode lasting k steps,
    as the predictor is scored), a copy that collides counts as a violation here: a shield must not
    prefer an action because its copies crash before they can violate.

    Args:
        policy: the behaviour policy the copies roll after the candidate (the agent's greedy policy).
        samples: N, copies per environment and candidate.
        horizon: k.
        seed: seeds the copies' streams (with each environment's key and step it fixes the estimate).
        shield: the runtime shield of the behaviour policy (the handcrafted one), or None.
        target: ``violation`` (rule violation or collision within k) or ``collision`` (collision only).
    """

    history = 1
    targets = ("violation", "collision")

    def __init__(self, policy: Policy, samples: int, horizon: int, seed: int = 0,
                 shield: SafetyModule | None = None, target: str = "violation") -> None:
        if target not in self.targets:
            raise ConfigError(f"oracle target must be one of {', '.join(self.targets)}, got {target!r}")
        self.oracle = Oracle(policy, samples, horizon, seed, shield)
        self.horizon, self.samples, self.target = int(horizon), int(samples), target
        self.name = f"oracle:{samples}"

    def bind_policy(self, policy: Policy) -> None:
        """Roll ``policy`` from now on (the agents of lockstep training, once they exist)."""
        self.oracle.policy = policy

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """Monte-Carlo probabilities from ``query.sim`` (which the copies leave unchanged)."""
        if query.sim is None:
            raise ConfigError("the oracle needs the simulator (it runs only inside a rollout)")
        return candidate_risks(self.oracle, query.sim, query.envs, query.keys, query.steps, candidates,
                               self.target)


def build(samples: str, context: SourceContext) -> OracleRisk:
    """N copies per candidate, rolling the run's behaviour policy behind the handcrafted shield."""
    if context.policy is None:
        raise ConfigError(f"risk source {context.spec} needs the behaviour policy its copies roll")
    return OracleRisk(context.policy, int(samples), context.horizon, context.seed,
                      HandcraftedSafety(context.highway, 0.0))
