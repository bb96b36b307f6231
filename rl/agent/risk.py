"""Risk sources: ``P(violation within k | recent history, candidate action)``, batched (docs/agent.md).

A :class:`RiskSource` answers for ``E`` environments and ``C`` candidate actions each at once. What
it may look at is a :class:`RiskQuery`: the last ``h`` physical states (the current one last), the
actions executed between them, and, for the simulator oracle, the simulator itself. The target is the
paper's rule violation (the static rule fails in a state ``s_{t+1..t+k}``; a collision counts as one);
a source that can also estimate the probability of a collision says so with ``targets``.

The sources that need no learned model live where they can: :class:`OracleRisk` here (it needs only
the simulator and the behaviour policy), the physics baselines and the ``fit-rnn`` artifact's heads in
:mod:`safelane.training.runtime.point_risk` (built by name in
:mod:`safelane.training.runtime.risk_sources`). A user's own source is any object with this protocol
(``module:attribute`` on the command line).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from safelane.core.definitions import N_ACTIONS, STATE_DIM
from safelane.core.errors import ConfigError
from safelane.rl.agent.oracle import Oracle
from safelane.rl.agent.safety import SafetyModule
from safelane.rl.highway.policies import Policy
from safelane.rl.highway.sim import HighwaySim

MARGIN_SCALE_M = 2.0
"""Scale of the logistic that turns a point prediction's rule margin into a probability [m]:
``P = 1 / (1 + exp(margin / scale))``, so a margin of 0 is 0.5 (AUPRC does not depend on it)."""


class RiskQuery(NamedTuple):
    """What a source may look at for ``E`` environments at one step (before acting)."""

    states: np.ndarray
    """The last h physical states ``(E, h, 20)``, the current one last (an episode's first state
    repeated where fewer exist)."""
    actions: np.ndarray
    """``(E, h)`` int64: the action executed after each state; the last column is the candidate's
    place (what a window's last action is), filled by the source for each candidate."""
    sim: HighwaySim | None = None
    """The simulator the environments run in (the oracle clones it); None outside a rollout."""
    envs: np.ndarray | None = None
    """Rows of ``sim`` of the E environments."""
    keys: np.ndarray | None = None
    """One integer per environment naming its episode (seeds the oracle's copies)."""
    steps: np.ndarray | None = None
    """Step index of each environment within its episode."""

    def windows(self, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(E * C, h, 20)`` states and ``(E * C, h)`` actions, environment-major.

        Each environment's window appears once per candidate, the candidate as its last action.
        """
        candidates = np.asarray(candidates, dtype=np.int64)
        c = candidates.shape[1]
        states = np.repeat(self.states, c, axis=0)
        actions = np.repeat(self.actions, c, axis=0)
        actions[:, -1] = candidates.reshape(-1)
        return states, actions


@runtime_checkable
class RiskSource(Protocol):
    """What a predictive shield needs from a risk source."""

    name: str
    """Short name used in reports (``persistence``, ``oracle:16``, …)."""
    horizon: int
    """k: the source estimates a violation within this many steps."""
    history: int
    """h: states the source looks at (1 for one that needs only the present)."""

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """``(E, C)`` probabilities in [0, 1] for candidate actions ``(E, C)``."""
        ...


def margin_probability(margin_m: np.ndarray, scale_m: float = MARGIN_SCALE_M) -> np.ndarray:
    """The logistic of :data:`MARGIN_SCALE_M`: a rule margin ``<= 0`` is a probability ``>= 0.5``.

    >>> margin_probability(np.array([-np.inf, 0.0, np.inf])).tolist()
    [1.0, 0.5, 0.0]
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return 1.0 / (1.0 + np.exp(np.clip(np.asarray(margin_m, np.float64) / scale_m, -700, 700)))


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

    def risk(self, query: RiskQuery, candidates: np.ndarray) -> np.ndarray:
        """Monte-Carlo probabilities from ``query.sim`` (which the copies leave unchanged)."""
        if query.sim is None:
            raise ConfigError("the oracle needs the simulator (it runs only inside a rollout)")
        candidates = np.asarray(candidates, dtype=np.int64)
        e, c = candidates.shape
        rows = np.repeat(np.arange(e), c)
        # pad to a power of two: the oracle keeps one simulator per batch size (a row's estimate does
        # not depend on the others: its copies' streams come from its key and step)
        size = 1 << max(e * c - 1, 0).bit_length()
        padded = np.r_[rows, np.zeros(size - e * c, dtype=np.int64)]
        firsts = np.r_[candidates.reshape(-1), np.zeros(len(padded) - e * c, dtype=np.int64)]
        est = self.oracle.estimate(query.sim, np.asarray(query.envs)[padded], np.asarray(query.keys)[padded],
                                   np.asarray(query.steps)[padded], first_actions=firsts)
        p = est.p_collision if self.target == "collision" else est.p_any
        return p[:e * c].reshape(e, c)


EPISODE_KEY_STRIDE = 1 << 20
"""Episode key of the oracle's streams: the environment's seed times this, plus its episodes so far
(as the oracle columns of a collection are keyed)."""


class EpisodeClock:
    """Each environment's episode key and step within it: what keys the oracle's streams in a rollout.

    Args:
        num_envs: environments; environment ``b`` is taken to be seeded ``b`` until :meth:`attach`.
    """

    def __init__(self, num_envs: int) -> None:
        self.seeds = np.arange(num_envs, dtype=np.int64)
        self.episodes = np.zeros(num_envs, dtype=np.int64)
        """Episodes each environment finished."""
        self.steps = np.zeros(num_envs, dtype=np.int64)
        """Steps of its current episode."""

    def attach(self, seeds: np.ndarray) -> None:
        """Environment ``b`` was first seeded ``seeds[b]``."""
        self.seeds = np.asarray(seeds, dtype=np.int64)

    def query(self, states: np.ndarray, actions: np.ndarray, sim: HighwaySim | None) -> RiskQuery:
        """A query of every environment's window, keyed by its episode and step."""
        return RiskQuery(states, actions, sim, np.arange(len(self.steps)),
                         self.seeds * EPISODE_KEY_STRIDE + self.episodes, self.steps.copy())

    def tick(self) -> None:
        """Every environment took a step."""
        self.steps += 1

    def start(self, mask: np.ndarray) -> None:
        """Environments in ``mask`` start their next episode."""
        mask = np.asarray(mask, dtype=bool)
        self.episodes += mask
        self.steps[mask] = 0

    def arrays(self) -> dict[str, np.ndarray]:
        """The counters (for a checkpoint)."""
        return {"episodes": self.episodes.copy(), "steps": self.steps.copy()}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`arrays` output."""
        self.episodes[...] = arrays["episodes"]
        self.steps[...] = arrays["steps"]


class History:
    """The last h states and executed actions of every environment, for :class:`RiskQuery`.

    At an episode's start the missing older pairs are copies of its first state and action (as the
    learned module pads its windows).
    """

    def __init__(self, num_envs: int, history: int) -> None:
        self.h = int(history)
        self.states = np.zeros((num_envs, self.h, STATE_DIM), dtype=np.float32)
        self.actions = np.zeros((num_envs, self.h), dtype=np.int64)
        self.filled = np.zeros(num_envs, dtype=np.int64)
        """States seen in the current episode (capped at h)."""

    def push_state(self, states: np.ndarray) -> None:
        """The current states ``(E, 20)`` become the windows' last state."""
        fresh = self.filled == 0
        self.states[:, :-1] = self.states[:, 1:]
        self.actions[:, :-1] = self.actions[:, 1:]
        self.states[:, -1] = states
        if fresh.any():
            self.states[fresh] = np.asarray(states, dtype=np.float32)[fresh, None, :]
        self.filled = np.minimum(self.filled + 1, self.h)

    def set_action(self, actions: np.ndarray) -> None:
        """The action executed in the current state (pads a fresh episode's history too)."""
        fresh = self.filled == 1
        self.actions[:, -1] = actions
        if fresh.any():
            self.actions[fresh] = np.asarray(actions)[fresh, None]

    def reset(self, mask: np.ndarray) -> None:
        """Environments in ``mask`` start a new episode."""
        self.filled[np.asarray(mask, dtype=bool)] = 0


def all_candidates(n: int) -> np.ndarray:
    """``(n, 8)``: every action for each of ``n`` environments."""
    return np.broadcast_to(np.arange(N_ACTIONS, dtype=np.int64), (n, N_ACTIONS)).copy()
