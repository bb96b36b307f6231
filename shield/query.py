"""Risk sources: ``P(violation within k | recent history, candidate action)``, batched (docs/agent.md).

A :class:`RiskSource` answers for ``E`` environments and ``C`` candidate actions each at once. What
it may look at is a :class:`RiskQuery`: the last ``h`` physical states (the current one last), the
actions executed between them, and, for the simulator oracle, the simulator itself. The target is the
paper's rule violation (the static rule fails in a state ``s_{t+1..t+k}``; a collision counts as one);
a source that can also estimate the probability of a collision says so with ``targets``.

The built-in sources are in :mod:`safelane.shield.sources`, named in the registry
(:data:`safelane.shield.specs.SOURCES`) and built by :func:`safelane.shield.build.build_source`. A
user's own source is any object with this protocol (``module:attribute`` on the command line).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Protocol, runtime_checkable

import numpy as np

from safelane.core.definitions import N_ACTIONS, STATE_DIM

if TYPE_CHECKING:
    from safelane.rl.highway.config import HighwayConfig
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

    def subset(self, rows: np.ndarray) -> RiskQuery:
        """The query of environments ``rows`` only."""
        pick = lambda a: None if a is None else a[rows]  # noqa: E731
        return RiskQuery(self.states[rows], self.actions[rows], self.sim, pick(self.envs), pick(self.keys),
                         pick(self.steps))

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

    The exponent is clipped at 700, so an infinite margin is about 1e-305, not 0:

    >>> [round(p, 12) for p in margin_probability(np.array([-np.inf, 0.0, np.inf])).tolist()]
    [1.0, 0.5, 0.0]
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return 1.0 / (1.0 + np.exp(np.clip(np.asarray(margin_m, np.float64) / scale_m, -700, 700)))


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


@dataclass(frozen=True)
class SourceContext:
    """What a registered source's builder is given besides its argument (``build(argument, context)``)."""

    spec: str
    """The source as written (``oracle:16``): its name in reports and messages."""
    highway: HighwayConfig
    """The environment (an artifact must match it)."""
    horizon: int
    """k of the run."""
    policy: Policy | None = None
    """The behaviour policy the oracle's copies roll (None where there is none)."""
    seed: int = 0
    """Seeds the oracle's copies."""
