"""Score risk sources on the states an evaluation visits (the open-loop half of the shield report).

The behaviour policy drives behind its runtime shield exactly as in evaluation (same seeds, same
episodes); at every step each source scores the action about to be executed, and nothing it says
changes the drive. A step's label is what happened next: the static rule failed, or the ego collided,
in one of the next k states. Steps whose episode hit the time limit before k more steps are left out
(their future is unknown); those before a collision are kept (the collision is their violation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safelane.core.definitions import N_ACTIONS
from safelane.rl.agent.quota import QuotaRollout
from safelane.rl.agent.safety import SafetyModule, allowed_actions
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import Policy
from safelane.rl.highway.safety_rule import static_violation
from safelane.shield.predictive import keep_executed, least_risk
from safelane.shield.query import EpisodeClock, History, RiskQuery, RiskSource, all_candidates


@dataclass
class VisitedScores:
    """Every scored step of the counted episodes."""

    scores: dict[str, np.ndarray]
    """Each source's probability for the executed action, ``(n,)`` per source name."""
    labels: np.ndarray
    """A violation (rule or collision) within k steps followed, ``(n,)``."""
    collision_labels: np.ndarray
    """A collision within k steps followed, ``(n,)``."""
    counterfactual: CounterfactualScores | None = None
    """Every candidate scored against the labelling oracle on the labelled steps (with a labeller)."""


@dataclass
class CounterfactualScores:
    """Every candidate of the labelled visited steps: each source's risks and the labelling oracle's."""

    sources: dict[str, np.ndarray]
    """``(m, 8)`` each source's risk of every action, per source name."""
    oracle: np.ndarray
    """``(m, 8)`` the labelling oracle's ``P(violation or collision within k)`` of every action."""
    allowed: np.ndarray
    """``(m, 8)`` the actions the base shield lets through."""
    executed: np.ndarray
    """``(m,)`` the action the base shield executed."""


def counterfactual_auprc(risks: np.ndarray, oracle: np.ndarray, allowed: np.ndarray) -> float:
    """Average precision of a source's risks of the allowed candidates against the oracle's probabilities.

    Each allowed candidate of each step is one item, a positive of weight ``p`` (the oracle's
    probability) and a negative of weight ``1 - p``
    (:func:`~safelane.predictor.metrics.soft_average_precision`): how well the source ranks the
    alternatives, not just the action about to be executed.

    >>> o = np.array([[1.0, 0.0], [0.0, 0.0]]); a = np.ones((2, 2), bool)
    >>> counterfactual_auprc(np.array([[0.8, 0.1], [0.2, 0.1]]), o, a)
    1.0
    """
    from safelane.predictor.metrics import soft_average_precision

    return soft_average_precision(oracle[allowed], risks[allowed])


def shield_choice(risks: np.ndarray, allowed: np.ndarray, executed: np.ndarray, threshold: float
                  ) -> np.ndarray:
    """The action a predictive shield of these risks executes (ties: the executed action, then the lowest).

    As :class:`~safelane.shield.predictive.PredictiveShield` chooses without the agent's Q-values:

    >>> shield_choice(np.array([[0.5, 0.2, 0.2]]), np.ones((1, 3), bool), np.array([0]), 0.3).tolist()
    [1]
    """
    flagged = risks[np.arange(len(risks)), executed] >= threshold
    return np.where(flagged, least_risk(risks, allowed, keep_executed(executed, risks.shape[1])), executed)


def shield_regret(risks: np.ndarray, oracle: np.ndarray, allowed: np.ndarray, executed: np.ndarray,
                  threshold: float) -> np.ndarray:
    """Per step: the oracle's risk of the action the source's shield executes, minus the least allowed one.

    0 for the Bayes-optimal choice.

    >>> o = np.array([[0.6, 0.1, 0.3]]); a = np.ones((1, 3), bool)
    >>> shield_regret(np.array([[0.5, 0.4, 0.2]]), o, a, np.array([0]), 0.3).round(3).tolist()
    [0.2]
    """
    chosen = shield_choice(risks, allowed, executed, threshold)
    least = np.where(allowed, oracle, np.inf).min(axis=1)
    return oracle[np.arange(len(chosen)), chosen] - least


def score_visited(policy: Policy, sources: list[RiskSource], episodes: int, config: HighwayConfig,
                  num_envs: int, seed: int, horizon: int, shield: SafetyModule | None = None,
                  labeller: RiskSource | None = None, every: int = 1) -> VisitedScores:
    """Drive ``episodes`` episodes (environment ``b`` seeded ``seed + b``) and score every step.

    Args:
        policy: the behaviour policy.
        sources: the risk sources (each with ``horizon`` k).
        episodes: episodes to count, as :func:`~safelane.rl.agent.evaluation.run_episodes` counts them.
        config: the highway.
        num_envs: environments in lockstep.
        seed: first environment seed.
        horizon: k of the labels.
        shield: the runtime shield the policy drives behind (its choice is what is scored).
        labeller: the oracle whose risks of every candidate the sources' are scored against (the
            counterfactual scores), on steps 0, ``every``, 2 ``every``, ... of each episode; None: none.
        every: the stride of the labelled steps.
    """
    roll = QuotaRollout(policy, episodes, config, num_envs, seed, shield)
    n = roll.num_envs
    history = History(n, max([int(s.history) for s in sources] + [1]))
    clock = EpisodeClock(n)
    clock.attach(np.arange(n, dtype=np.int64) + seed)
    open_: list[list[tuple[np.ndarray, bool, bool]]] = [[] for _ in range(n)]
    kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    cf_open: list[list[tuple]] = [[] for _ in range(n)]
    cf_kept: list[tuple] = []
    while roll.running:
        states = roll.states
        act = roll.decide()
        history.push_state(states)
        history.set_action(act.executed)
        query = clock.query(history.states, history.actions, roll.sim)
        scores = np.stack([_scored(s, query, act.executed) for s in sources], axis=1)
        if labeller is not None:
            _label_candidates(cf_open, labeller, sources, query, states, act.executed, clock.steps, every,
                              shield)
        out = roll.step(act)
        r = out.result
        next_states = np.where(out.ended[:, None], r.final_states, r.states)
        violated = static_violation(next_states, config) | r.collisions
        for b in range(n):
            open_[b].append((scores[b], bool(violated[b]), bool(r.collisions[b])))
        for b in out.counted:
            kept.append(_labelled(open_[b], horizon, bool(r.terminations[b])))
            cf_kept.extend(cf_open[b])
        for b in np.flatnonzero(out.ended):
            open_[b], cf_open[b] = [], []
        clock.tick()
        clock.start(out.ended)
        history.reset(out.ended)
    visited = _stacked(kept, [s.name for s in sources])
    if labeller is not None:
        visited.counterfactual = _stacked_candidates(cf_kept, [s.name for s in sources])
    return visited


def _label_candidates(cf_open: list[list[tuple]], labeller: RiskSource, sources: list[RiskSource],
                      query: RiskQuery, states: np.ndarray, executed: np.ndarray, steps: np.ndarray,
                      every: int, shield: SafetyModule | None) -> None:
    """Every candidate of the labelled environments, scored by each source and by the labeller."""
    rows = np.flatnonzero(steps % every == 0)
    if not len(rows):
        return
    sub = query.subset(rows)
    candidates = all_candidates(len(rows))
    oracle = np.asarray(labeller.risk(sub, candidates), dtype=np.float64)
    risks = [_every_action(s, sub, candidates) for s in sources]
    allowed = allowed_actions(shield, np.asarray(states)[rows])
    for i, b in enumerate(rows):
        cf_open[b].append(([r[i] for r in risks], oracle[i], allowed[i], int(executed[b])))


def _every_action(source: RiskSource, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
    """``(E, 8)`` a source's risk of every action (one call of ``risk_all`` where it has one)."""
    own = _own_history(source, query)
    score = getattr(source, "risk_all", None)
    return np.asarray(score(own) if score is not None else source.risk(own, candidates), dtype=np.float64)


def _own_history(source: RiskSource, query: RiskQuery) -> RiskQuery:
    """The query cut to the source's own history length h."""
    h = int(source.history)
    return query._replace(states=query.states[:, -h:], actions=query.actions[:, -h:])


def _stacked_candidates(kept: list[tuple], names: list[str]) -> CounterfactualScores:
    if not kept:
        empty = np.zeros((0, N_ACTIONS))
        return CounterfactualScores({n: empty for n in names}, empty, empty.astype(bool),
                                    np.zeros(0, np.int64))
    return CounterfactualScores({n: np.array([k[0][i] for k in kept]) for i, n in enumerate(names)},
                                np.array([k[1] for k in kept]), np.array([k[2] for k in kept]),
                                np.array([k[3] for k in kept], dtype=np.int64))


def _scored(source: RiskSource, query: RiskQuery, executed: np.ndarray) -> np.ndarray:
    """The source's probability of the executed action, on its own history length."""
    return np.asarray(source.risk(_own_history(source, query), executed[:, None]), dtype=np.float64)[:, 0]


def _labelled(steps: list[tuple[np.ndarray, bool, bool]], k: int, collided: bool
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scores and within-k labels of one episode's steps (time-limited tails left out)."""
    t_end = len(steps)
    scores = np.array([s for s, _, _ in steps]).reshape(t_end, -1)
    violated = np.array([v for _, v, _ in steps], dtype=bool)
    crashed = np.array([c for _, _, c in steps], dtype=bool)
    keep = np.array([collided or t + k <= t_end for t in range(t_end)], dtype=bool)
    within = np.array([violated[t:t + k].any() for t in range(t_end)], dtype=bool)
    crash = np.array([crashed[t:t + k].any() for t in range(t_end)], dtype=bool)
    return scores[keep], within[keep], crash[keep]


def _stacked(kept: list, names: list[str]) -> VisitedScores:
    if not kept:
        empty = np.zeros(0)
        return VisitedScores({name: empty for name in names}, empty.astype(bool), empty.astype(bool))
    scores = np.concatenate([s for s, _, _ in kept])
    return VisitedScores({name: scores[:, i] for i, name in enumerate(names)},
                         np.concatenate([w for _, w, _ in kept]), np.concatenate([c for _, _, c in kept]))
