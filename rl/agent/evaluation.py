"""Roll a policy out on the batched simulator and summarise it per traffic density.

Episodes are assigned to environments up front (environment ``b`` runs a fixed quota), so the set of
counted episodes does not depend on which ones happen to end first: stopping "after N episodes" on an
autoresetting batch would otherwise over-count short, colliding episodes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from safelane.core.definitions import COLLISION_CAUSES
from safelane.rl.agent.episode_stats import EpisodeStats
from safelane.rl.agent.quota import QuotaRollout
from safelane.rl.agent.safety import SafetyModule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import Policy

Z_95 = 1.959963984540054
"""Standard normal quantile for a two-sided 95 % interval."""


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    >>> [round(x, 4) for x in wilson_interval(5, 100)]
    [0.0215, 0.1118]
    """
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # at p = 0 (or 1) the bound is exactly 0 (1); rounding would leave it a hair inside the estimate
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)
    hi = 1.0 if successes >= trials else min(1.0, centre + half)
    return (lo, hi)


@dataclass(frozen=True)
class EpisodeRecord:
    """Summary of one finished episode."""

    n_traffic: int
    """Traffic vehicles in the episode."""
    steps: int
    """Steps taken."""
    collided: bool
    """The episode ended in a collision."""
    total_reward: float
    """Undiscounted return."""
    mean_speed_mps: float
    """Average ego speed over the episode's steps."""
    lane_changes: int
    """Ego lane-index changes."""
    rule_violations: int
    """Steps after which the static rule failed."""
    overrides: int = 0
    """Actions the runtime shield replaced."""
    collision_cause: str = "none"
    """Class of the collision that ended the episode (:data:`~safelane.core.definitions.COLLISION_CAUSES`)."""
    responsible: bool = False
    """The ego was responsible for that collision by RSS."""
    cost: float = 0.0
    """Episodic cost (sum of the per-step ``cost``)."""
    env_seed: int = -1
    """The seed of the environment that ran it (``seed + b``; -1 where unknown)."""
    index: int = 0
    """Its place among that environment's episodes (0: the first, which starts from ``env_seed``'s
    reset; later ones continue the environment's random stream)."""


def mean_ci95(values, weights=None, z: float = Z_95) -> tuple[float, float]:
    """Normal-approximation 95 % interval of a (weighted) mean of independent episodes.

    With ``weights`` (e.g. steps) the mean is the ratio ``sum(w x) / sum(w)``, whose standard error is
    the delta method's ``sqrt(sum(w^2 (x - mean)^2)) / sum(w)``. One value gives a zero-width interval.

    >>> [round(x, 3) for x in mean_ci95([1.0, 2.0, 3.0])]
    [0.868, 3.132]
    """
    x = np.asarray(values, dtype=np.float64)
    w = np.ones_like(x) if weights is None else np.asarray(weights, dtype=np.float64)
    mean = float((w * x).sum() / w.sum())
    if len(x) < 2:
        return (mean, mean)
    se = math.sqrt(float((w * w * (x - mean) ** 2).sum()) * len(x) / (len(x) - 1)) / float(w.sum())
    return (mean - z * se, mean + z * se)


@dataclass(frozen=True, kw_only=True)
class DensityStats(EpisodeStats):
    """Aggregate of the episodes in one traffic-density bin."""

    LEADING: ClassVar[tuple[str, ...]] = ("label",)

    label: str
    """Bin label, e.g. ``"10-14"`` vehicles."""


@dataclass
class RolloutResult:
    """Every counted episode of a rollout plus throughput."""

    episodes: list[EpisodeRecord] = field(default_factory=list)
    """Finished episodes, in completion order."""
    env_steps: int = 0
    """Environment steps simulated (including uncounted ones past an environment's quota)."""
    wall_s: float = 0.0
    """Wall time of the rollout [s]."""


def run_episodes(policy: Policy, episodes: int, config: HighwayConfig, num_envs: int, seed: int,
                 on_episode: Callable[[EpisodeRecord], None] | None = None,
                 shield: SafetyModule | None = None) -> RolloutResult:
    """Run exactly ``episodes`` episodes of ``policy``; environment ``b`` is seeded ``seed + b``.

    With a ``shield``, its pre-action check replaces unsafe actions before they are executed (a
    runtime shield, as during training) and the replacements are counted per episode.
    """
    roll = QuotaRollout(policy, episodes, config, num_envs, seed, shield)
    acc = _Accumulators(roll.num_envs)
    done = np.zeros(roll.num_envs, dtype=np.int64)  # counted episodes of each environment
    result = RolloutResult()
    start = time.perf_counter()
    while roll.running:
        act = roll.decide()
        acc.overrides += act.override
        out = roll.step(act)
        result.env_steps += roll.num_envs
        acc.add(out.result)
        for b in out.counted:
            record = replace(acc.finish(b, int(out.n_traffic[b]), bool(out.result.terminations[b])),
                             env_seed=seed + int(b), index=int(done[b]))
            done[b] += 1
            result.episodes.append(record)
            if on_episode is not None:
                on_episode(record)
        for b in np.flatnonzero(out.ended):
            acc.clear(b)
    result.wall_s = time.perf_counter() - start
    return result


class _Accumulators:
    def __init__(self, n: int) -> None:
        self.steps = np.zeros(n, dtype=np.int64)
        self.reward = np.zeros(n)
        self.speed = np.zeros(n)
        self.lane_changes = np.zeros(n, dtype=np.int64)
        self.violations = np.zeros(n, dtype=np.int64)
        self.overrides = np.zeros(n, dtype=np.int64)
        self.cost = np.zeros(n)
        self.cause = np.zeros(n, dtype=np.int64)
        self.responsible = np.zeros(n, dtype=bool)

    def add(self, r) -> None:
        self.steps += 1
        self.reward += r.rewards
        ended = r.terminations | r.truncations
        speed_after = np.where(ended, r.final_states[:, 1], r.states[:, 1])
        self.speed += speed_after
        self.lane_changes += r.lane_changes
        self.violations += r.rule_violations
        self.cost += r.costs
        self.cause = np.where(r.collisions, r.collision_causes, self.cause)
        self.responsible |= r.ego_responsible

    def finish(self, b: int, n_traffic: int, collided: bool) -> EpisodeRecord:
        return EpisodeRecord(n_traffic, int(self.steps[b]), collided, float(self.reward[b]),
                             float(self.speed[b] / self.steps[b]), int(self.lane_changes[b]),
                             int(self.violations[b]), int(self.overrides[b]),
                             COLLISION_CAUSES[int(self.cause[b])], bool(self.responsible[b]),
                             float(self.cost[b]))

    def clear(self, b: int) -> None:
        self.steps[b] = 0
        self.reward[b] = 0.0
        self.speed[b] = 0.0
        self.lane_changes[b] = 0
        self.violations[b] = 0
        self.overrides[b] = 0
        self.cost[b] = 0.0
        self.cause[b] = 0
        self.responsible[b] = False


def density_bins(lo: int, hi: int, width: int) -> list[tuple[int, int]]:
    """Inclusive bins of ``width`` vehicles covering ``lo..hi``.

    >>> density_bins(5, 25, 5)
    [(5, 9), (10, 14), (15, 19), (20, 24), (25, 25)]
    """
    return [(a, min(a + width - 1, hi)) for a in range(lo, hi + 1, width)]


def summarise(records: list[EpisodeRecord], bins: list[tuple[int, int]]) -> list[DensityStats]:
    """Per-bin statistics; bins without episodes are left out."""
    out = []
    for a, b in bins:
        sel = [r for r in records if a <= r.n_traffic <= b]
        if sel:
            out.append(_stats(f"{a}-{b}" if a != b else f"{a}", sel))
    return out


def overall(records: list[EpisodeRecord]) -> DensityStats:
    """Statistics over all episodes."""
    return _stats("all", records)


def _stats(label: str, sel: list[EpisodeRecord]) -> DensityStats:
    n = len(sel)
    collisions = sum(r.collided for r in sel)
    responsible = sum(r.collided and r.responsible for r in sel)
    steps = sum(r.steps for r in sel)
    speeds, lengths = [r.mean_speed_mps for r in sel], [r.steps for r in sel]
    causes = {c: sum(r.collided and r.collision_cause == c for r in sel) for c in COLLISION_CAUSES[1:]}
    return DensityStats(
        label=label, episodes=n, collisions=collisions, collision_rate=collisions / n,
        collision_ci95=wilson_interval(collisions, n),
        responsible_collisions=responsible, responsible_rate=responsible / n,
        responsible_ci95=wilson_interval(responsible, n), collision_causes=causes,
        mean_speed_mps=sum(r.mean_speed_mps * r.steps for r in sel) / steps,
        mean_speed_ci95=mean_ci95(speeds, lengths),
        lane_changes_per_episode=sum(r.lane_changes for r in sel) / n,
        rule_violations_per_100_steps=100.0 * sum(r.rule_violations for r in sel) / steps,
        mean_return=sum(r.total_reward for r in sel) / n,
        mean_return_ci95=mean_ci95([r.total_reward for r in sel]),
        cost_per_episode=sum(r.cost for r in sel) / n,
        overrides_per_episode=sum(r.overrides for r in sel) / n,
    )
