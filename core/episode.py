"""The recorded episode (what the agent's recorder hands to the dataset writer) and where episodes start."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class EpisodeData(NamedTuple):
    """One recorded episode, ``T`` steps (physical units; traffic lists have ``n_traffic`` columns)."""

    env: int
    """Environment index within the batch."""
    seed: int
    """Seed of that environment (its later episodes continue the same random stream)."""
    n_traffic: int
    state: np.ndarray
    """``(T, 20)`` physical states before each action."""
    next_state: np.ndarray
    """``(T, 20)`` states after each action."""
    policy_action: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    collision: np.ndarray
    override: np.ndarray
    rule_violation: np.ndarray
    ego_y: np.ndarray
    ego_v: np.ndarray
    traffic_dx: np.ndarray
    """``(T, n_traffic)``."""
    traffic_y: np.ndarray
    traffic_v: np.ndarray
    cost: np.ndarray
    """``(T,)`` the simulator's per-step cost."""
    collision_cause: np.ndarray
    """``(T,)`` collision class codes (:data:`~safelane.rl.highway.responsibility.COLLISION_CAUSES`)."""
    ego_responsible: np.ndarray
    """``(T,)`` the ego is responsible for the step's collision by RSS."""
    collision_vehicle: np.ndarray
    """``(T,)`` index of the traffic vehicle hit (-1 without a collision)."""
    oracle_p_step: np.ndarray | None = None
    """``(T, k)`` the simulator oracle's ``P(violation at step t+j)``, when collected with one."""
    oracle_p_within: np.ndarray | None = None
    """``(T,)`` its ``P(violation within k)``."""
    oracle_mean_future: np.ndarray | None = None
    """``(T, k, 20)`` its mean future states."""
    cf_risk: np.ndarray | None = None
    """``(T, 8)`` each candidate's oracle ``P(violation or collision within k)`` (NaN: not labelled)."""
    cf_allowed: np.ndarray | None = None
    """``(T, 8)`` the candidates the handcrafted shield lets through."""
    policy_prob: np.ndarray | None = None
    """``(T,)`` the behaviour policy's probability of ``policy_action``."""


def episode_starts(episode_id: np.ndarray) -> np.ndarray:
    """Rows where each run of equal episode ids starts (none for no rows).

    >>> episode_starts(np.array([4, 4, 9, 2])).tolist()
    [0, 2, 3]
    """
    if len(episode_id) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, episode_id[1:] != episode_id[:-1]])
