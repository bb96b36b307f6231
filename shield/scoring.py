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

from safelane.rl.agent.quota import QuotaRollout
from safelane.rl.agent.safety import SafetyModule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import Policy
from safelane.rl.highway.safety_rule import static_violation
from safelane.shield.query import EpisodeClock, History, RiskQuery, RiskSource


@dataclass
class VisitedScores:
    """Every scored step of the counted episodes."""

    scores: dict[str, np.ndarray]
    """Each source's probability for the executed action, ``(n,)`` per source name."""
    labels: np.ndarray
    """A violation (rule or collision) within k steps followed, ``(n,)``."""
    collision_labels: np.ndarray
    """A collision within k steps followed, ``(n,)``."""


def score_visited(policy: Policy, sources: list[RiskSource], episodes: int, config: HighwayConfig,
                  num_envs: int, seed: int, horizon: int, shield: SafetyModule | None = None
                  ) -> VisitedScores:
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
    """
    roll = QuotaRollout(policy, episodes, config, num_envs, seed, shield)
    n = roll.num_envs
    history = History(n, max([int(s.history) for s in sources] + [1]))
    clock = EpisodeClock(n)
    clock.attach(np.arange(n, dtype=np.int64) + seed)
    open_: list[list[tuple[np.ndarray, bool, bool]]] = [[] for _ in range(n)]
    kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    while roll.running:
        act = roll.decide()
        history.push_state(roll.states)
        history.set_action(act.executed)
        query = clock.query(history.states, history.actions, roll.sim)
        scores = np.stack([_scored(s, query, act.executed) for s in sources], axis=1)
        out = roll.step(act)
        r = out.result
        next_states = np.where(out.ended[:, None], r.final_states, r.states)
        violated = static_violation(next_states, config) | r.collisions
        for b in range(n):
            open_[b].append((scores[b], bool(violated[b]), bool(r.collisions[b])))
        for b in out.counted:
            kept.append(_labelled(open_[b], horizon, bool(r.terminations[b])))
        for b in np.flatnonzero(out.ended):
            open_[b] = []
        clock.tick()
        clock.start(out.ended)
        history.reset(out.ended)
    return _stacked(kept, [s.name for s in sources])


def _scored(source: RiskSource, query: RiskQuery, executed: np.ndarray) -> np.ndarray:
    """The source's probability of the executed action, on its own history length."""
    h = int(source.history)
    own = query._replace(states=query.states[:, -h:], actions=query.actions[:, -h:])
    return np.asarray(source.risk(own, executed[:, None]), dtype=np.float64)[:, 0]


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
