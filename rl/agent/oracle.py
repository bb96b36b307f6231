"""The simulator oracle: Monte-Carlo violation probabilities from the full simulator state.

A predictor sees the 20 affordance indicators; the simulator knows everything else (every vehicle's
kinematics and driver type, hard-brake timers, lane-change targets). Cloning an environment's full
state into ``samples`` copies with fresh random streams and rolling the *same* behaviour policy
(its greedy choice, the shield, epsilon exploration) ``horizon`` steps forward estimates the
Bayes-optimal ``P(violation at step j)`` and ``P(violation within k)`` given everything that can be
known at time ``t``: no predictor of the indicators can beat it, up to its Monte-Carlo error.

A violation at step ``j`` is the label the predictor is scored on: the static rule fails in
``s_{t+j}`` (:func:`safelane.rl.highway.safety_rule.static_violation`). The predictor is scored only
on windows whose episode continues to ``t + k``, so the probabilities are conditioned on the same
event: the copies whose episode ended before step ``k`` are left out (all copies are used, with an
ended copy's last label carried forward, when none survives; ``survivors`` says how many did).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safelane.core.definitions import STATE_DIM
from safelane.core.errors import ConfigError
from safelane.rl.agent.quota import behave
from safelane.rl.agent.safety import SafetyModule
from safelane.rl.highway.policies import Policy
from safelane.rl.highway.safety_rule import static_violation
from safelane.rl.highway.sim import HighwaySim

ORACLE_STREAM = 0x0AC1E
"""Random-stream number of the oracle's copies (independent of the simulator's and the agents')."""
MAX_CACHED_SIMS = 8
"""Simulators of distinct sizes the oracle keeps for its copies (each is loaded anew every call)."""


@dataclass(frozen=True)
class OracleEstimate:
    """Monte-Carlo estimates for a batch of environments at one step."""

    p_at_step: np.ndarray
    """``P(violation at step j)``, ``(E, k)``."""
    p_within: np.ndarray
    """``P(violation at any step 1..k)``, ``(E,)``."""
    mean_future: np.ndarray
    """Mean future indicators ``E[s_{t+j}]`` over the same copies, ``(E, k, 20)``."""
    survivors: np.ndarray
    """Copies whose episode lasted to step ``k`` (the conditioning event), ``(E,)``."""
    p_any: np.ndarray
    """``P(violation or collision within k)`` over all copies (no conditioning: what a shield needs),
    ``(E,)``."""
    p_collision: np.ndarray
    """``P(collision within k)`` over all copies, ``(E,)``."""


class Oracle:
    """Roll ``samples`` copies of environments forward with a behaviour policy.

    A policy with ``for_rows(envs)`` (one agent per environment, as in lockstep training) is bound to
    the environment of each copy: ``policy.for_rows(envs_of_copies).act(obs, states)``.

    Args:
        policy: the behaviour policy (as collected: greedy for a trained agent).
        samples: copies per environment (N).
        horizon: steps ahead (k).
        seed: seeds the copies' random streams and the exploration; with the environment's key
            (e.g. its episode seed) and step, it fixes the estimate.
        shield: the runtime shield the behaviour policy ran with, if any.
        epsilon: the exploration rate the behaviour policy ran with.
    """

    def __init__(self, policy: Policy, samples: int, horizon: int, seed: int = 0,
                 shield: SafetyModule | None = None, epsilon: float = 0.0) -> None:
        if samples < 1 or horizon < 1:
            raise ConfigError(f"oracle samples and horizon must be >= 1, got {samples} and {horizon}")
        self.policy, self.samples, self.horizon = policy, int(samples), int(horizon)
        self.seed, self.shield, self.epsilon = int(seed), shield, float(epsilon)
        self._sims: dict[int, HighwaySim] = {}

    def estimate(self, sim: HighwaySim, envs: np.ndarray, keys: np.ndarray, steps: np.ndarray,
                 first_actions: np.ndarray | None = None) -> OracleEstimate:
        """Estimates for environments ``envs`` of ``sim`` in their current state (before acting).

        Args:
            sim: the simulator whose environments are cloned (not changed).
            envs: environment indices, ``(E,)``.
            keys: one integer per environment naming its episode (e.g. its seed and episode index),
                mixed into the copies' random streams.
            steps: the step index of each environment within its episode.
            first_actions: the action every copy of environment ``e`` executes first, ``(E,)``
                (what a predictor sees as the window's last action); None lets the behaviour policy
                choose it too.
        """
        envs = np.asarray(envs, dtype=np.int64)
        E, N, k = len(envs), self.samples, self.horizon
        copies = self._copies(sim, envs, keys, steps)
        rng = np.random.default_rng([self.seed, *_digest(keys, steps)])
        viol = np.zeros((E * N, k), dtype=bool)
        future = np.zeros((E * N, k, STATE_DIM))
        ended = np.zeros(E * N, dtype=bool)
        ended_before_k = np.zeros(E * N, dtype=bool)
        collided = np.zeros(E * N, dtype=bool)
        obs, states = copies.current()
        policy = self.policy.for_rows(np.repeat(envs, N)) if hasattr(self.policy, "for_rows") else self.policy
        for j in range(k):
            actions = behave(policy, obs, states, self.epsilon, rng, self.shield).executed
            if j == 0 and first_actions is not None:
                actions = np.repeat(np.asarray(first_actions, dtype=np.int64), N)
            r = copies.step(actions)
            stop = r.terminations | r.truncations
            next_states = np.where(stop[:, None], r.final_states, r.states)
            live = ~ended
            future[live, j] = next_states[live]
            viol[live, j] = static_violation(next_states[live], sim.config)
            future[ended, j] = future[ended, j - 1]
            viol[ended, j] = viol[ended, j - 1]
            collided |= live & r.collisions
            if j < k - 1:
                ended_before_k |= live & stop
            ended |= stop
            obs, states = r.obs, r.states
        return _summarize(viol.reshape(E, N, k), future.reshape(E, N, k, STATE_DIM),
                          ~ended_before_k.reshape(E, N), collided.reshape(E, N))

    def _copies(self, sim: HighwaySim, envs: np.ndarray, keys: np.ndarray, steps: np.ndarray) -> HighwaySim:
        """A simulator holding ``samples`` copies of each environment, with fresh random streams."""
        n = len(envs) * self.samples
        copies = self._sims.get(n)
        if copies is None or copies.config != sim.config:
            if len(self._sims) >= MAX_CACHED_SIMS or any(s.config != sim.config for s in self._sims.values()):
                self._sims = {}  # sizes shrink as a collection ends; a shield asks for a few sizes
            copies = self._sims[n] = HighwaySim(n, sim.config, autoreset=True)
        state = {name: np.repeat(value[envs], self.samples, axis=0) for name, value in sim.arrays().items()}
        copy_index = np.tile(np.arange(self.samples, dtype=np.uint64), len(envs))
        base = np.repeat(_mix(_mix(np.asarray(keys, np.uint64) ^ np.uint64(self.seed))
                              + np.asarray(steps, np.uint64)), self.samples)
        state["rng"] = _mix(base * np.uint64(ORACLE_STREAM) + copy_index)
        copies.load(state)
        return copies


def candidate_risks(oracle: Oracle, sim: HighwaySim, envs: np.ndarray, keys: np.ndarray, steps: np.ndarray,
                    candidates: np.ndarray, target: str = "violation") -> np.ndarray:
    """``(E, C)`` probabilities of each environment's candidate actions, with common random numbers.

    Every candidate of an environment is rolled on the same copies' streams (they depend on its key and
    step, not on the candidate), so the candidates are compared on the same futures. ``target``
    ``violation`` is ``P(rule violation or collision within k)`` over all copies, ``collision`` the
    collision alone. The batch is padded to a power of two: the oracle keeps one simulator per batch
    size, and a row's estimate does not depend on the others.
    """
    candidates = np.asarray(candidates, dtype=np.int64)
    e, c = candidates.shape
    rows = np.repeat(np.arange(e), c)
    size = 1 << max(e * c - 1, 0).bit_length()
    padded = np.r_[rows, np.zeros(size - e * c, dtype=np.int64)]
    firsts = np.r_[candidates.reshape(-1), np.zeros(len(padded) - e * c, dtype=np.int64)]
    est = oracle.estimate(sim, np.asarray(envs)[padded], np.asarray(keys)[padded], np.asarray(steps)[padded],
                          first_actions=firsts)
    p = est.p_collision if target == "collision" else est.p_any
    return p[:e * c].reshape(e, c)


def _summarize(viol: np.ndarray, future: np.ndarray, survived: np.ndarray, collided: np.ndarray
               ) -> OracleEstimate:
    """Average over the surviving copies, or over all of them where none survived.

    ``p_any`` and ``p_collision`` average over all copies.
    """
    weight = np.where(survived.any(axis=1, keepdims=True), survived, True).astype(np.float64)
    weight /= weight.sum(axis=1, keepdims=True)
    p_at = np.einsum("en,enk->ek", weight, viol)
    p_within = np.einsum("en,en->e", weight, viol.any(axis=2))
    mean_future = np.einsum("en,enkd->ekd", weight, future)
    p_any = (viol.any(axis=2) | collided).mean(axis=1)
    return OracleEstimate(p_at, p_within, mean_future, survived.sum(axis=1), p_any, collided.mean(axis=1))


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer on an array (wrapping uint64 arithmetic)."""
    with np.errstate(over="ignore"):
        z = np.asarray(z, np.uint64) + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def _digest(keys: np.ndarray, steps: np.ndarray) -> list[int]:
    """Two integers summarizing the batch (seeds the exploration draws of this call)."""
    z = _mix(_mix(np.asarray(keys, np.uint64)) + np.asarray(steps, np.uint64))
    return [int(np.bitwise_xor.reduce(z)), len(z)]
