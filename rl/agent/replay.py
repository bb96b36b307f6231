"""Preallocated per-agent replay buffers: the safe (or single uniform) buffer and the collision buffer.

Each :class:`RingBuffer` holds ``(n_agents, capacity, ...)`` arrays and overwrites its oldest rows
when full. ``terminated`` is stored as given; truncation is never stored as terminal (a time-limit end
still bootstraps), and every collision-buffer sample is terminal (the paper's Algorithm 1: ``y = r``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from safelane.core.definitions import STATE_DIM
from safelane.core.errors import ConfigError
from safelane.rl.highway.rng import randint

FIELDS = ("obs", "actions", "rewards", "next_obs", "terminal", "costs")
"""Arrays of a buffer, in checkpoint order."""


class RingBuffer:
    """One ring buffer per agent, stacked.

    Args:
        n_agents: number of agents (rows).
        capacity: transitions kept per agent (>= 1).
    """

    def __init__(self, n_agents: int, capacity: int) -> None:
        if capacity < 1:
            raise ConfigError(f"buffer capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.obs = np.zeros((n_agents, capacity, STATE_DIM), dtype=np.float32)
        self.actions = np.zeros((n_agents, capacity), dtype=np.int64)
        self.rewards = np.zeros((n_agents, capacity), dtype=np.float32)
        self.next_obs = np.zeros((n_agents, capacity, STATE_DIM), dtype=np.float32)
        self.terminal = np.zeros((n_agents, capacity), dtype=np.bool_)
        self.costs = np.zeros((n_agents, capacity), dtype=np.float32)
        self.size = np.zeros(n_agents, dtype=np.int64)
        self.pos = np.zeros(n_agents, dtype=np.int64)

    def add(self, mask: np.ndarray, obs, actions, rewards, next_obs, terminal, costs=None) -> None:
        """Append one transition for each agent where ``mask`` (the other arrays are per agent).

        ``costs`` (default 0) is kept beside the reward, for the Lagrangian's ``r - lambda * c``.
        """
        costs = np.zeros(len(mask), dtype=np.float32) if costs is None else costs
        _add(mask, self.pos, self.size, self.capacity, self.as_tuple(),
             (np.ascontiguousarray(obs, dtype=np.float32),
              np.ascontiguousarray(actions, dtype=np.int64),
              np.ascontiguousarray(rewards, dtype=np.float32),
              np.ascontiguousarray(next_obs, dtype=np.float32),
              np.ascontiguousarray(terminal, dtype=np.bool_),
              np.ascontiguousarray(costs, dtype=np.float32)))

    def as_tuple(self) -> tuple[np.ndarray, ...]:
        """(obs, actions, rewards, next_obs, terminal, costs) for the compiled sampler."""
        return (self.obs, self.actions, self.rewards, self.next_obs, self.terminal, self.costs)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array, for a checkpoint (views, not copies)."""
        return {**{f: getattr(self, f) for f in FIELDS}, "size": self.size, "pos": self.pos}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore from :meth:`arrays` output (shapes must match)."""
        for name, value in arrays.items():
            current = getattr(self, name)
            if current.shape != value.shape:
                raise ConfigError(f"buffer array {name!r} has shape {value.shape}, expected {current.shape}")
            current[...] = value


@nb.njit(cache=True)
def _add(mask, pos, size, capacity, dst, src):
    for a in range(mask.shape[0]):
        if not mask[a]:
            continue
        j = pos[a]
        dst[0][a, j] = src[0][a]
        dst[1][a, j] = src[1][a]
        dst[2][a, j] = src[2][a]
        dst[3][a, j] = src[3][a]
        dst[4][a, j] = src[4][a]
        dst[5][a, j] = src[5][a]
        pos[a] = (j + 1) % capacity
        size[a] = min(size[a] + 1, capacity)


@nb.njit(cache=True)
def sample_into(a, main, main_size, coll, coll_size, dual, multiplier, rng, out):
    """Draw agent ``a``'s mini-batch into ``out`` = (obs, actions, rewards, next_obs, terminal).

    With ``dual`` and a non-empty collision buffer, the first half comes from the safe buffer and the
    second half from the collision buffer (50 % / 50 %); otherwise all rows come from ``main``. The
    reward drawn is ``r - multiplier * c`` (``multiplier`` is 0 but for the Lagrangian variant).
    """
    obs, actions, rewards, next_obs, terminal = out
    n = actions.shape[0]
    n_main = n // 2 if dual and coll_size > 0 else n
    for i in range(n):
        src, size = (main, main_size) if i < n_main else (coll, coll_size)
        j = randint(rng, a, size)
        obs[i] = src[0][a, j]
        actions[i] = src[1][a, j]
        rewards[i] = src[2][a, j] - multiplier * src[5][a, j]
        next_obs[i] = src[3][a, j]
        terminal[i] = src[4][a, j]
