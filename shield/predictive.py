"""The runtime predictive shield: a pre-action safety module driven by a risk source (docs/agent.md).

Each step the risk of the action about to be executed is scored (one batched call for every
environment). Where it is at or above the threshold τ, every allowed action is scored (one batched
call for the flagged environments) and the one of lowest risk is executed instead, ties broken by the
agent's preference (its Q-values; without them the action about to be executed, then the lowest
index). Stacked on a base module (the handcrafted shield), the base checks first, the predictive
check scores the base's choice, and "allowed" means an action the base would let through; alone,
every action is allowed.

The shield keeps the last h states and executed actions of every environment (a predictor's window)
and, attached to the simulator of the rollout, each environment's episode key and step (the oracle's
streams), so it is one module for ``evaluate``, ``record``, ``simulate``, training and the gymnasium
wrapper.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from safelane.core.checks import check_range
from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError
from safelane.rl.agent.agents_policy import AgentsPolicy
from safelane.rl.agent.safety import PreActionVerdict, SafetyModule, allowed_actions
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states
from safelane.rl.highway.sim import HighwaySim
from safelane.shield.agents import q_values_of
from safelane.shield.query import EpisodeClock, History, RiskQuery, RiskSource, all_candidates

Preference = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Scores ``(E, 8)`` of every action in physical states ``(E, 20)`` of environments ``rows (E,)``; higher
is preferred (the agent's Q-values; ``rows`` matters where each environment has its own agent)."""


class PredictiveShield:
    """Replace an action whose predicted risk is at or above ``threshold`` by the allowed one of least risk.

    Args:
        source: the risk source.
        threshold: τ in [0, 1].
        num_envs: environments (one history each).
        base: the module it stacks on (the handcrafted shield), or None to replace it.
        preference: the agent's action scores, for ties (None: keep the action about to be executed).
        penalty: R of a replaced action when the module shields training (0 in evaluation).
        q_values: instead of ``preference``, the agent whose Q-values break ties: a Stable-Baselines3
            DQN, a safelane agent or ``f(obs) -> (B, 8)`` (:func:`safelane.shield.agents.q_values_of`).
        config: the highway whose observations ``q_values`` sees (the base's, else the default one).
    """

    name = "predictive"

    def __init__(self, source: RiskSource, threshold: float, num_envs: int = 1,
                 base: SafetyModule | None = None, preference: Preference | None = None, penalty: float = 0.0,
                 *, q_values: Any = None, config: HighwayConfig | None = None) -> None:
        check_range("risk threshold", threshold, at_least=0.0, at_most=1.0)
        check_range("penalty", penalty, at_least=0.0)
        check_range("num_envs", num_envs, at_least=1)
        if q_values is not None:
            if preference is not None:
                raise ConfigError("give preference or q_values, not both")
            preference = q_values_of(q_values, config or getattr(base, "config", None))
        self.source, self.threshold, self.base = source, float(threshold), base
        self.preference, self.penalty = preference, float(penalty)
        self.history = History(num_envs, int(source.history))
        self.sim: HighwaySim | None = None
        self.clock = EpisodeClock(num_envs)
        self.last_risk = np.zeros(num_envs)
        """Risk of the action the base let through, at the last step."""
        self.last_flagged = np.zeros(num_envs, dtype=bool)
        """Where that risk was at or above the threshold."""
        self.flagged = 0
        """Steps flagged since the shield was made (all environments)."""

    def attach(self, sim: HighwaySim, seeds: np.ndarray, agents=None) -> None:
        """Run beside ``sim``, whose environment ``b`` was first seeded ``seeds[b]``.

        With ``agents`` (the ``AgentBatch`` of lockstep training, environment ``e`` driven by agent ``e``),
        an oracle source's copies roll each agent's current greedy policy, and ties are broken by its
        Q-values (a shield with the handcrafted base, whose config normalizes the observations).
        """
        self.sim = sim
        self.clock.attach(seeds)
        if agents is None:
            return
        policy = AgentsPolicy(agents)
        bind = getattr(self.source, "bind_policy", None)  # a source that rolls the agents (the oracle)
        if bind is not None:
            bind(policy)
        config = getattr(self.base, "config", None)
        if self.preference is None and config is not None:
            self.preference = lambda states, rows: policy.q(normalize_states(states, config), rows)

    def pre_action(self, states: np.ndarray, actions: np.ndarray) -> PreActionVerdict:
        """The base's verdict, then the predictive check of what it lets through."""
        actions = np.asarray(actions, dtype=np.int64)
        self.history.push_state(states)
        executed, margin = actions, np.full(len(actions), np.nan)
        if self.base is not None:
            base = self.base.pre_action(states, actions)
            executed, margin = np.where(base.unsafe, base.replacement, actions), base.margin_m
        query = self.query()
        every = self._risk_all(query)
        if every is not None:  # one forward pass scores every action (a per-action model)
            risk = every[np.arange(len(executed)), executed]
        else:
            risk = np.asarray(self.source.risk(query, executed[:, None]), dtype=np.float64)[:, 0]
        flagged = risk >= self.threshold
        final = executed.copy()
        if flagged.any():
            rows = np.flatnonzero(flagged)
            final[rows] = self._least_risk(rows, np.asarray(states)[rows], executed[rows], query,
                                           None if every is None else every[rows])
        self.history.set_action(final)
        self.clock.tick()
        self.last_risk, self.last_flagged = risk, flagged
        self.flagged += int(flagged.sum())
        return PreActionVerdict(final != actions, final, margin)

    def query(self) -> RiskQuery:
        """What the source may look at now, for every environment."""
        return self.clock.query(self.history.states, self.history.actions, self.sim)

    def _risk_all(self, query: RiskQuery) -> np.ndarray | None:
        """``(E, 8)`` from a source that scores every action in one call (``risk_all``), else None."""
        score = getattr(self.source, "risk_all", None)
        return None if score is None else np.asarray(score(query), dtype=np.float64)

    def _least_risk(self, rows: np.ndarray, states: np.ndarray, executed: np.ndarray, query: RiskQuery,
                    every: np.ndarray | None = None) -> np.ndarray:
        """The allowed action of least risk for each flagged environment ``rows`` (``every``: known risks)."""
        n = len(states)
        risk = every if every is not None else \
            np.asarray(self.source.risk(query.subset(rows), all_candidates(n)), dtype=np.float64)
        pref = np.asarray(self.preference(states, rows), dtype=np.float64) if self.preference is not None \
            else keep_executed(executed)
        return least_risk(risk, allowed_actions(self.base, states), pref)

    def post_action(self, states, actions, next_states, collisions) -> None:
        """The shield acts before the step only."""
        return None

    def episode_start(self, mask: np.ndarray) -> None:
        """Environments in ``mask`` start a new episode (empty history, next episode key)."""
        mask = np.asarray(mask, dtype=bool)
        self.history.reset(mask)
        self.clock.start(mask)
        if self.base is not None:
            self.base.episode_start(mask)

    def arrays(self) -> dict[str, np.ndarray]:
        """The histories and episode counters (for a checkpoint)."""
        h = self.history
        return {"states": h.states.copy(), "actions": h.actions.copy(), "filled": h.filled.copy(),
                **self.clock.arrays()}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`arrays` output."""
        h = self.history
        for target, key in ((h.states, "states"), (h.actions, "actions"), (h.filled, "filled")):
            target[...] = arrays[key]
        self.clock.load(arrays)


def keep_executed(executed: np.ndarray, actions: int = N_ACTIONS) -> np.ndarray:
    """``(n, actions)`` tie-breaks without the agent's: the executed action first, then the lowest.

    >>> keep_executed(np.array([2]), 4).tolist()
    [[-0.0, -1.0, inf, -3.0]]
    """
    n = len(executed)
    pref = -np.arange(actions, dtype=np.float64)[None].repeat(n, axis=0)
    pref[np.arange(n), executed] = np.inf
    return pref


def least_risk(risk: np.ndarray, allowed: np.ndarray, preference: np.ndarray) -> np.ndarray:
    """``(n,)``: each row's allowed action of least risk (risks rounded to 12 digits), ties by preference."""
    masked = np.where(allowed, np.round(risk, 12), np.inf)
    return np.lexsort((-preference, masked), axis=1)[:, 0].astype(np.int64)
