"""Shields compared paired by episode: the comparison one policy can have (no agents to pair by).

Behind every shield the policy drives the same episode slots: ``(traffic, env_seed, index)``
(:class:`~safelane.training.runtime.records.EpisodeRow`). Each endpoint's difference from the base
shield is the mean over the slots of ``shield - base``, stratified by density (and by agent where there
are several): each stratum's mean difference and its variance, combined with equal weights, as the
agent-paired report pools densities. Collisions and ego-responsible collisions are paired binary
outcomes: each stratum's difference of paired proportions has the Agresti–Min interval (half a count
added to each cell of the 2 × 2 table, then Wald), which keeps its coverage where collisions are rare;
speed, return and overrides have the stratified paired t-interval (Welch–Satterthwaite degrees of
freedom). ``tests/training/test_episode_pairs.py`` measures the coverage of both by simulation.

These intervals are conditional on the policy: they speak for new episodes of *this* agent (its
training seed fixed), not for other training seeds, which only a comparison paired by agent can.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from safelane.training.reports.seed_stats import CONFIDENCE, PairedDifference, verdict
from safelane.training.runtime.records import EpisodeRow

BINARY = ("collision_rate", "responsible_rate")
"""Endpoints that are paired binary outcomes per episode."""
EPISODE_METHOD = ("paired by episode slot, stratified by density (and agent): Agresti–Min for collisions, "
                  "Welch–Satterthwaite t for speed, return and overrides")
"""How an episode-paired difference's interval is made."""
EPISODE_CONDITIONING = ("conditional on the policy: its episodes are paired by environment seed and order, "
                        "so the interval speaks for new episodes of this agent, not for other training seeds")
"""The sentence an episode-paired report carries about what its intervals hold for."""


def endpoint_of(row: EpisodeRow, endpoint: str) -> float:
    """One episode's value of a report endpoint (``collision_rate`` is 0/1 for an episode)."""
    return {"collision_rate": float(row.collision), "responsible_rate": float(row.responsible),
            "mean_speed_mps": row.mean_speed_mps, "mean_return": row.total_return,
            "overrides_per_episode": float(row.overrides)}[endpoint]


@dataclass(frozen=True)
class EpisodePairedDifference(PairedDifference):
    """A :class:`PairedDifference` over episode slots (``seeds`` counts the pairs)."""

    strata: int = 1
    """Density (and agent) strata the estimate combines."""
    centre: float = math.nan
    """The interval's centre (Agresti–Min's adjusted difference for a binary endpoint, else ``mean``)."""
    se: float = math.nan
    """Its standard error."""
    df: float = math.inf
    """Degrees of freedom of its t quantile (infinite: the normal one)."""

    def two_sided_p(self) -> float:
        """The p-value of "no difference" that this interval inverts (Holm's step-down reads it)."""
        if self.reason is not None or not self.se > 0:
            return 1.0 if self.reason is not None or self.centre == 0 else 0.0
        from scipy.stats import norm, t

        z = abs(self.centre) / self.se
        return float(2.0 * (norm.sf(z) if self.df == math.inf else t.sf(z, self.df)))

    def to_dict(self) -> dict:
        """JSON form: the per-episode values, with this interval's method."""
        return {**super().to_dict(), "method": EPISODE_METHOD, "strata": self.strata,
                "conditioning": EPISODE_CONDITIONING}


def paired_strata(a: list[np.ndarray], b: list[np.ndarray], binary: bool) -> EpisodePairedDifference:
    """The stratified paired difference ``mean(a - b)`` of per-stratum paired values.

    Args:
        a: each stratum's values behind the shield ``(n_k,)``.
        b: the same slots' values behind the base shield.
        binary: 0/1 outcomes (Agresti–Min per stratum) rather than continuous (t, Welch–Satterthwaite).
    """
    k = len(a)
    flat_a, flat_b = np.concatenate(a), np.concatenate(b)
    values = {"a_values": tuple(float(x) for x in flat_a), "b_values": tuple(float(x) for x in flat_b)}
    means = [float(np.mean(x - y)) for x, y in zip(a, b, strict=True)]
    mean, base, n = float(np.mean(means)), float(np.mean([np.mean(y) for y in b])), int(len(flat_a))
    if min(len(x) for x in a) < 2 or not (np.isfinite(flat_a).all() and np.isfinite(flat_b).all()):
        reason = "fewer than 2 episodes in a density, or a value that is not a number"
        return EpisodePairedDifference(mean, (math.nan, math.nan), base, n, "undecided", reason, **values,
                                       strata=k)
    from scipy.stats import norm, t

    centre, variance, df = (_agresti_min if binary else _welch)(a, b)
    level = 0.5 + CONFIDENCE / 2
    half = float(norm.ppf(level) if df == math.inf else t.ppf(level, df)) * math.sqrt(variance)
    lo, hi = centre - half, centre + half
    return EpisodePairedDifference(mean, (lo, hi), base, n, verdict(lo, hi), **values, strata=k,
                                   centre=centre, se=math.sqrt(variance), df=df)


def _agresti_min(a: list[np.ndarray], b: list[np.ndarray]) -> tuple[float, float, float]:
    """Centre and variance of the stratified Agresti–Min difference of paired proportions."""
    centres, variances = [], []
    for x, y in zip(a, b, strict=True):
        n = len(x) + 2.0
        p10 = (float(np.sum((x == 1) & (y == 0))) + 0.5) / n
        p01 = (float(np.sum((x == 0) & (y == 1))) + 0.5) / n
        centres.append(p10 - p01)
        variances.append((p10 + p01 - (p10 - p01) ** 2) / n)
    k = len(a)
    return float(np.mean(centres)), float(np.sum(variances)) / k**2, math.inf


def _welch(a: list[np.ndarray], b: list[np.ndarray]) -> tuple[float, float, float]:
    """Centre, variance and Welch–Satterthwaite degrees of freedom of the stratified paired mean."""
    diffs = [x - y for x, y in zip(a, b, strict=True)]
    centre = float(np.mean([d.mean() for d in diffs]))
    v = np.array([d.var(ddof=1) / len(d) for d in diffs])  # each stratum's variance of its mean
    n = np.array([len(d) for d in diffs])
    total = float(v.sum())
    if total == 0.0:
        return centre, 0.0, math.inf
    return centre, total / len(a) ** 2, total**2 / float(np.sum(v**2 / (n - 1)))


def by_episode(episodes: list[EpisodeRow], base: str, endpoints: tuple[str, ...]
               ) -> dict[str, dict[str, EpisodePairedDifference]]:
    """``{shield: {endpoint: difference from base}}`` over the slots every shield drove.

    Strata are (policy, traffic); a slot missing behind a shield or the base (there should be none) is
    left out of that comparison.
    """
    table: dict[str, dict[tuple, EpisodeRow]] = defaultdict(dict)
    for row in episodes:
        table[row.shield][(row.policy, *row.key)] = row
    if base not in table:
        raise ValueError(f"no episodes behind the base shield {base!r}")
    out: dict[str, dict[str, EpisodePairedDifference]] = {}
    for shield, rows in table.items():
        if shield == base:
            continue
        slots = sorted(set(rows) & set(table[base]))
        strata: dict[tuple, list[tuple]] = defaultdict(list)
        for slot in slots:
            strata[slot[:2]].append(slot)
        out[shield] = {}
        for e in endpoints:
            a = [np.array([endpoint_of(rows[s], e) for s in group]) for _, group in sorted(strata.items())]
            b = [np.array([endpoint_of(table[base][s], e) for s in group])
                 for _, group in sorted(strata.items())]
            out[shield][e] = paired_strata(a, b, e in BINARY)
    return out


def pooled_values(episodes: list[EpisodeRow], endpoints: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """``{shield: {endpoint: value}}``: the mean over (policy, density) strata of each stratum's mean."""
    groups: dict[str, dict[tuple, list[EpisodeRow]]] = defaultdict(lambda: defaultdict(list))
    for row in episodes:
        groups[row.shield][(row.policy, row.traffic)].append(row)
    return {shield: {e: float(np.mean([np.mean([endpoint_of(r, e) for r in rs]) for rs in strata.values()]))
                     for e in endpoints} for shield, strata in groups.items()}
