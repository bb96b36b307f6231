"""Double DQN for a stack of independent agents (the paper's Table I; docs/agent.md).

:class:`AgentBatch` holds every agent's online and target parameters, Adam moments and random stream.
Acting and learning are single compiled calls over all agents: with one agent they run on one
thread; with several, agents are spread over numba's threads (``prange``), which is how 9 agents
(variants x seeds) train in one process. Agent ``a`` depends only on its own seed, so a batched run
equals separate runs.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError
from safelane.rl.agent import qnet
from safelane.rl.agent.config import DDQNConfig
from safelane.rl.agent.replay import RingBuffer, sample_into
from safelane.rl.highway.rng import randint, seed_state, uniform

AGENT_STREAM = 1
"""Random stream (see :func:`safelane.rl.highway.rng.seed_state`) of an agent's exploration and sampling."""


def epsilon_at(env_steps: np.ndarray, cfg: DDQNConfig) -> np.ndarray:
    """Linearly decayed exploration rate after ``env_steps`` steps.

    >>> epsilon_at(np.array([0, 50_000, 10**6]), DDQNConfig()).round(3).tolist()
    [1.0, 0.525, 0.05]
    """
    frac = np.minimum(np.asarray(env_steps, dtype=np.float64) / max(cfg.epsilon_decay_steps, 1), 1.0)
    return cfg.epsilon_start + frac * (cfg.epsilon_end - cfg.epsilon_start)


# --- compiled acting and learning --------------------------------------------------------------
@nb.njit(cache=True)
def _act_one(a, theta, obs, epsilon, rng, out):
    if uniform(rng, a) < epsilon[a]:
        out[a] = randint(rng, a, N_ACTIONS)
    else:
        out[a] = np.argmax(qnet._forward(theta[a], obs[a:a + 1])[0][0])


@nb.njit(cache=True)
def act_serial(theta, obs, epsilon, rng, active, out):
    """epsilon-greedy action of each active agent for its observation ``obs[a]`` (one thread)."""
    for a in range(theta.shape[0]):
        if active[a]:
            _act_one(a, theta, obs, epsilon, rng, out)


@nb.njit(cache=True, parallel=True)
def act_parallel(theta, obs, epsilon, rng, active, out):
    """As :func:`act_serial`, agents spread over threads."""
    for a in nb.prange(theta.shape[0]):
        if active[a]:
            _act_one(a, theta, obs, epsilon, rng, out)


@nb.njit(cache=True)
def _learn_one(a, theta, target, adam_m, adam_v, steps, main, main_size, coll, coll_size, dual,
               multiplier, rng, batch, gamma, lr, huber, losses):
    obs = np.empty((batch, main[0].shape[2]), dtype=np.float32)
    actions = np.empty(batch, dtype=np.int64)
    rewards = np.empty(batch, dtype=np.float32)
    next_obs = np.empty_like(obs)
    terminal = np.empty(batch, dtype=np.bool_)
    sample_into(a, main, main_size[a], coll, coll_size[a], dual[a], multiplier[a], rng,
                (obs, actions, rewards, next_obs, terminal))
    steps[a] += 1
    losses[a] = qnet._update_one(theta[a], target[a], adam_m[a], adam_v[a], steps[a], obs, actions,
                                 rewards, next_obs, terminal, gamma, lr, huber,
                                 np.empty(theta.shape[1], dtype=np.float32))


@nb.njit(cache=True)
def learn_serial(theta, target, adam_m, adam_v, steps, active, main, main_size, coll, coll_size,
                 dual, multiplier, rng, batch, gamma, lr, huber, losses):
    """Sample a mini-batch and take one double-DQN step for each active agent (one thread)."""
    for a in range(theta.shape[0]):
        if active[a]:
            _learn_one(a, theta, target, adam_m, adam_v, steps, main, main_size, coll, coll_size,
                       dual, multiplier, rng, batch, gamma, lr, huber, losses)


@nb.njit(cache=True, parallel=True)
def learn_parallel(theta, target, adam_m, adam_v, steps, active, main, main_size, coll, coll_size,
                   dual, multiplier, rng, batch, gamma, lr, huber, losses):
    """As :func:`learn_serial`, agents spread over threads."""
    for a in nb.prange(theta.shape[0]):
        if active[a]:
            _learn_one(a, theta, target, adam_m, adam_v, steps, main, main_size, coll, coll_size,
                       dual, multiplier, rng, batch, gamma, lr, huber, losses)


class AgentBatch:
    """Parameters, optimizer state and random streams of ``len(seeds)`` DDQN agents.

    Args:
        seeds: one seed per agent (network init, exploration, replay sampling).
        config: learner hyperparameters.
    """

    STATE_ARRAYS = ("theta", "target", "adam_m", "adam_v", "adam_steps", "updates", "rng")
    """Arrays that make up the agents' state (checkpointed)."""

    def __init__(self, seeds: list[int], config: DDQNConfig) -> None:
        qnet.single_threaded_blas()
        self.config = config
        self.seeds = [int(s) for s in seeds]
        self.n_agents = len(self.seeds)
        self.theta = qnet.init_params(self.seeds)
        self.target = self.theta.copy()
        self.adam_m = np.zeros_like(self.theta)
        self.adam_v = np.zeros_like(self.theta)
        self.adam_steps = np.zeros(self.n_agents, dtype=np.int64)
        self.updates = np.zeros(self.n_agents, dtype=np.int64)
        self.rng = np.array([seed_state(s, AGENT_STREAM) for s in self.seeds], dtype=np.uint64)
        parallel = self.n_agents > 1
        self._act = act_parallel if parallel else act_serial
        self._learn = learn_parallel if parallel else learn_serial

    def act(self, obs: np.ndarray, epsilon: np.ndarray, active: np.ndarray) -> np.ndarray:
        """epsilon-greedy actions ``(A,)`` for one observation per agent ``obs (A, 20)``."""
        out = np.zeros(self.n_agents, dtype=np.int64)
        self._act(self.theta, np.ascontiguousarray(obs, dtype=np.float32),
                  np.asarray(epsilon, dtype=np.float64), self.rng, active, out)
        return out

    def greedy(self, agent: int, obs: np.ndarray) -> np.ndarray:
        """Greedy actions of one agent for a batch of observations ``(n, 20)``."""
        q = qnet.q_values(self.theta[agent:agent + 1], np.ascontiguousarray(obs, dtype=np.float32)[None])
        return q[0].argmax(axis=1)

    def learn(self, active: np.ndarray, main: RingBuffer, collision: RingBuffer,
              dual: np.ndarray, multiplier: np.ndarray | None = None) -> np.ndarray:
        """One gradient step for each active agent; returns the losses (NaN where inactive).

        Agent ``a`` learns from ``r - multiplier[a] * c`` (default: the reward alone). Target networks
        are synced every ``target_sync_every`` updates of each agent.
        """
        losses = np.full(self.n_agents, np.nan)
        multiplier = np.zeros(self.n_agents) if multiplier is None else np.asarray(multiplier, np.float64)
        c = self.config
        self._learn(self.theta, self.target, self.adam_m, self.adam_v, self.adam_steps, active,
                    main.as_tuple(), main.size, collision.as_tuple(), collision.size,
                    dual, multiplier, self.rng, c.batch_size, c.gamma, c.lr, c.loss == "huber", losses)
        self.updates += active
        sync = active & (self.updates % c.target_sync_every == 0)
        if sync.any():
            self.target[sync] = self.theta[sync]
        return losses

    def arrays(self) -> dict[str, np.ndarray]:
        """The agents' state arrays (views), for a checkpoint."""
        return {name: getattr(self, name) for name in self.STATE_ARRAYS}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore from :meth:`arrays` output; shapes and dtypes must match."""
        for name in self.STATE_ARRAYS:
            current, value = getattr(self, name), arrays[name]
            if current.shape != value.shape or current.dtype != value.dtype:
                raise ConfigError(f"agent array {name!r} is {value.dtype}{list(value.shape)}, "
                                  f"expected {current.dtype}{list(current.shape)}")
            current[...] = value
