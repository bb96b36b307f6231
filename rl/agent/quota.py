"""The one fixed-quota rollout loop and the behaviour step every rollout shares.

Evaluation (:func:`safelane.rl.agent.evaluation.run_episodes`), recording
(:func:`safelane.rl.agent.rollout.record_episodes`) and the oracle's copies
(:class:`safelane.rl.agent.oracle.Oracle`) pick actions the same way: the policy's choice, replaced by a
uniformly random action with probability ``epsilon``, then by the shield's replacement where its
pre-action check finds it unsafe. Evaluation and recording also run episodes the same way: environment
``b`` is seeded ``seed + b`` and runs a fixed quota of episodes, so which episodes are kept does not
depend on which end first. Both live here once, so the code that makes runs reproducible cannot drift.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from safelane.core.checks import check_range
from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError
from safelane.rl.agent.safety import SafetyModule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import Policy
from safelane.rl.highway.sim import HighwaySim, StepResult


class Behaviour(NamedTuple):
    """What a behaviour policy did at one step, per environment."""

    chosen: np.ndarray
    """The policy's action after exploration (the dataset's ``policy_action``)."""
    executed: np.ndarray
    """The action the simulator executes (the shield's replacement where it overrode)."""
    override: np.ndarray
    """Where the shield replaced the chosen action."""
    propensity: np.ndarray | None = None
    """The probability the behaviour gave ``chosen``: ``1 - epsilon + epsilon / 8`` where it is the
    policy's own choice, ``epsilon / 8`` elsewhere (the policy taken to be deterministic)."""


def behave(policy: Policy, obs: np.ndarray, states: np.ndarray, epsilon: float = 0.0,
           rng: np.random.Generator | None = None, shield: SafetyModule | None = None) -> Behaviour:
    """One step of a behaviour policy: act, explore with probability ``epsilon``, then shield.

    ``rng`` is drawn from only when ``epsilon > 0`` (one uniform per environment, then one action each).
    """
    greedy = chosen = np.asarray(policy.act(obs, states), dtype=np.int64)
    if epsilon > 0:
        explore = rng.random(len(chosen)) < epsilon
        chosen = np.where(explore, rng.integers(0, N_ACTIONS, len(chosen)), chosen)
    propensity = np.where(chosen == greedy, 1.0 - epsilon + epsilon / N_ACTIONS, epsilon / N_ACTIONS)
    if shield is None:
        return Behaviour(chosen, chosen, np.zeros(len(chosen), dtype=bool), propensity)
    verdict = shield.pre_action(states, chosen)
    executed = np.where(verdict.unsafe, verdict.replacement, chosen)
    return Behaviour(chosen, executed, verdict.unsafe, propensity)


def check_episodes(episodes: object) -> int:
    """``episodes`` as a positive integer, or a :class:`ConfigError`."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes <= 0:
        raise ConfigError(f"episodes must be a positive integer, got {episodes!r}")
    return episodes


class Outcome(NamedTuple):
    """One lockstep step of a :class:`QuotaRollout`."""

    result: StepResult
    """What the simulator returned."""
    n_traffic: np.ndarray
    """Vehicles of each environment's episode that this step belonged to."""
    ended: np.ndarray
    """Environments whose episode ended at this step (counted or not)."""
    counted: np.ndarray
    """Indices of the environments whose ended episode is within their quota (kept, in order)."""


class QuotaRollout:
    """``episodes`` episodes on ``num_envs`` environments, each environment running a fixed quota.

    Environment ``b`` is seeded ``seed + b`` and runs ``episodes // num_envs`` episodes (one more for the
    first ``episodes % num_envs``); an environment past its quota keeps stepping in lockstep, and its
    episodes are not counted. Drive it as ``while r.running: b = r.decide(); ...; out = r.step(b)``.
    """

    def __init__(self, policy: Policy, episodes: int, config: HighwayConfig, num_envs: int, seed: int,
                 shield: SafetyModule | None = None, epsilon: float = 0.0,
                 rng: np.random.Generator | None = None) -> None:
        episodes = check_episodes(episodes)
        check_range("epsilon", epsilon, at_least=0.0, at_most=1.0)
        self.num_envs = min(num_envs, episodes)
        self.policy, self.shield, self.epsilon, self.rng = policy, shield, epsilon, rng
        self.sim = HighwaySim(self.num_envs, config)
        n = self.num_envs
        self.quota = np.full(n, episodes // n) + (np.arange(n) < episodes % n)
        self.obs, self.states = self.sim.reset(seeds=[seed + b for b in range(n)])
        if hasattr(shield, "attach"):  # a predictive shield keys the oracle's streams by episode
            shield.attach(self.sim, np.arange(n, dtype=np.int64) + seed)

    @property
    def running(self) -> bool:
        """Whether an environment still has episodes to run."""
        return bool((self.quota > 0).any())

    def decide(self) -> Behaviour:
        """The behaviour policy's actions in the current states."""
        return behave(self.policy, self.obs, self.states, self.epsilon, self.rng, self.shield)

    def step(self, behaviour: Behaviour) -> Outcome:
        """Execute ``behaviour.executed``; count the episodes that ended within their quota."""
        n_traffic = self.sim.n_traffic
        r = self.sim.step(behaviour.executed)
        ended = r.terminations | r.truncations
        counted = np.flatnonzero(ended & (self.quota > 0))
        self.quota[counted] -= 1
        if self.shield is not None:
            self.shield.episode_start(ended)
        self.obs, self.states = r.obs, r.states
        return Outcome(r, n_traffic, ended, counted)
