"""Seed-level statistics for the paper's claims: paired effects, verdicts and power.

An RL result is a sample of seeds, not of episodes: the episodes of one seed share its networks, so
pooling them as if independent (a Wilson interval over all episodes) claims more certainty than the
experiment has, and such a verdict can flip on another machine. Here every interval is over
**seeds**, **paired**: seed ``i`` of both variants shares its initial weights and its evaluation
episodes. Below :data:`BOOTSTRAP_MIN_SEEDS` seeds it is the paired t-interval of the per-seed
differences (correct coverage at any n for normal differences); from there on rliable's stratified
bootstrap (seeds resampled independently within each stratum, e.g. each traffic density, the same
resampled seeds for both variants). Verdict words come only from these intervals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CONFIDENCE = 0.95
"""Coverage of every interval."""
N_BOOTSTRAP = 10_000
"""Bootstrap replicates per interval."""


@dataclass(frozen=True)
class Effect:
    """How variant ``a`` compares with variant ``b`` on one endpoint, over seeds."""

    estimate: float
    """Relative change ``pooled(a) / pooled(b) - 1`` (-0.2: a is 20 % lower)."""
    ci95: tuple[float, float]
    """Seed-level interval of the estimate (see ``method``)."""
    difference: float
    """``pooled(a) - pooled(b)``, in the endpoint's units."""
    difference_ci95: tuple[float, float]
    """Its interval."""
    seeds: int
    """Paired seeds the comparison rests on."""
    verdict: str
    """``lower``, ``higher`` or ``tie`` (the interval of the difference holds 0)."""
    method: str = "paired t"
    """How the intervals were made: ``paired t`` (fewer than :data:`BOOTSTRAP_MIN_SEEDS` seeds) or
    ``stratified seed bootstrap``."""


BOOTSTRAP_MIN_SEEDS = 20
"""Fewest seeds for the percentile bootstrap. Below it the intervals are the paired t-interval of the
per-seed differences: a bootstrap over few seeds has few distinct resamples and undercovers (about
80 % instead of 95 % at 4 seeds, ``tests/training/test_seed_stats.py``)."""


def pooled(values: np.ndarray) -> np.ndarray:
    """Mean over strata of the mean over seeds; ``values`` is ``(..., seeds, strata)``."""
    return values.mean(axis=-2).mean(axis=-1)


def paired_effect(a: np.ndarray, b: np.ndarray, n_boot: int = N_BOOTSTRAP, seed: int = 0,
                  method: str = "auto") -> Effect:
    """Compare ``a`` with ``b``: per-seed, per-stratum values, ``(seeds, strata)``, row i paired.

    Args:
        a: the endpoint of variant a (e.g. the collision rate per seed and density).
        b: the same for variant b, with the same seeds in the same rows.
        n_boot: bootstrap replicates.
        seed: seed of the resampling (the interval is reproducible).
        method: ``auto`` (the t-interval below :data:`BOOTSTRAP_MIN_SEEDS` seeds, else the bootstrap),
            ``t`` or ``bootstrap``.

    Returns:
        The effect, its intervals and the verdict.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[0] < 2:
        raise ValueError(f"need two (seeds >= 2, strata) arrays of one shape, got {a.shape} and {b.shape}")
    if method not in ("auto", "t", "bootstrap"):
        raise ValueError(f"method must be auto, t or bootstrap, got {method!r}")
    if method == "t" or method == "auto" and a.shape[0] < BOOTSTRAP_MIN_SEEDS:
        return _t_effect(a, b)
    n_seeds, n_strata = a.shape
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n_seeds, size=(n_boot, n_seeds, n_strata))   # seeds resampled per stratum
    cols = np.arange(n_strata)[None, None, :]
    ra, rb = pooled(a[idx, cols]), pooled(b[idx, cols])
    lo_q, hi_q = (1 - CONFIDENCE) / 2, 1 - (1 - CONFIDENCE) / 2
    diff = ra - rb
    d_lo, d_hi = (float(x) for x in np.quantile(diff, [lo_q, hi_q]))
    base = float(pooled(b))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(rb > 0, ra / rb - 1.0, np.nan)
    rel_ci = tuple(float(x) for x in np.nanquantile(rel, [lo_q, hi_q])) if np.isfinite(rel).any() \
        else (math.nan, math.nan)
    return Effect(float(pooled(a)) / base - 1.0 if base > 0 else math.nan, rel_ci,
                  float(pooled(a) - pooled(b)), (d_lo, d_hi), n_seeds, verdict(d_lo, d_hi),
                  "stratified seed bootstrap")


def _t_effect(a: np.ndarray, b: np.ndarray) -> Effect:
    """The paired t-interval of the per-seed differences of the pooled endpoint (strata averaged per seed).

    The relative interval is the difference's divided by ``pooled(b)`` (the base taken as known).
    """
    d = paired_t(a.mean(axis=1), b.mean(axis=1))
    base = float(pooled(b))
    rel = (d.ci95[0] / base, d.ci95[1] / base) if base > 0 else (math.nan, math.nan)
    return Effect(float(pooled(a)) / base - 1.0 if base > 0 else math.nan, rel, d.mean, d.ci95, d.seeds,
                  verdict(*d.ci95))


def verdict(lo: float, hi: float) -> str:
    """``lower`` when the whole interval of a - b is below 0, ``higher`` above it, else ``tie``."""
    if hi < 0:
        return "lower"
    if lo > 0:
        return "higher"
    return "tie"


def paired_sd(a: np.ndarray, b: np.ndarray) -> float:
    """Standard deviation over seeds of the per-seed difference of the pooled endpoint."""
    per_seed = np.asarray(a, dtype=np.float64).mean(axis=-1) - np.asarray(b, dtype=np.float64).mean(axis=-1)
    return float(np.std(per_seed, ddof=1))


def power(seeds: int, effect: float, sd: float, alpha: float = 1 - CONFIDENCE) -> float:
    """Power of a two-sided paired t-test with ``seeds`` pairs to detect a mean difference ``effect``.

    >>> round(power(10, 1.0, 1.0), 3)   # Cohen's d = 1 with 10 pairs
    0.803
    """
    from scipy.stats import nct, t

    df = seeds - 1
    crit = t.ppf(1 - alpha / 2, df)
    shift = effect / (sd / math.sqrt(seeds))
    return float(1 - nct.cdf(crit, df, shift) + nct.cdf(-crit, df, shift))


def seeds_for_power(effect: float, sd: float, target: float = 0.8, alpha: float = 1 - CONFIDENCE,
                    most: int = 10_000) -> int:
    """Fewest paired seeds whose test detects a difference ``effect`` with probability ``target``.

    Args:
        effect: the difference to detect (e.g. 20 % of the baseline's collision rate).
        sd: the standard deviation over seeds of the per-seed difference (:func:`paired_sd`).
        target: the power wanted.
        alpha: the test's two-sided level.
        most: give up above this many seeds.

    >>> seeds_for_power(0.5, 1.0)   # Cohen's d = 0.5 needs 34 pairs for 80 % power
    34
    """
    if not (effect > 0 and sd > 0):
        raise ValueError(f"need effect > 0 and sd > 0, got {effect} and {sd}")
    for n in range(2, most + 1):
        if power(n, effect, sd, alpha) >= target:
            return n
    raise ValueError(f"more than {most} seeds would be needed")


def normalized_auc(curves: np.ndarray, low: float, high: float) -> np.ndarray:
    """Area under each seed's learning curve, scaled to [0, 1] by the returns ``low`` .. ``high``.

    ``curves`` is ``(seeds, blocks)`` of block-mean returns on a common block grid; the area is the
    mean over blocks of ``(r - low) / (high - low)``, so 1 means "at ``high`` from the first block".
    """
    if not high > low:
        raise ValueError(f"need high > low, got {low} and {high}")
    return ((np.asarray(curves, dtype=np.float64) - low) / (high - low)).mean(axis=-1)


def episodes_to_threshold(curves: np.ndarray, episodes: np.ndarray, threshold: float) -> np.ndarray:
    """Per seed, the first block end where the block-mean return reaches ``threshold`` (inf if never)."""
    curves = np.asarray(curves, dtype=np.float64)
    reached = curves >= threshold
    first = np.where(reached.any(axis=-1), reached.argmax(axis=-1), -1)
    ep = np.asarray(episodes, dtype=np.float64)
    return np.where(first >= 0, ep[np.maximum(first, 0)], np.inf)


def mean_interval(values: np.ndarray, n_boot: int = N_BOOTSTRAP, seed: int = 0,
                  bounds: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """95 % interval of the mean over seeds of each column of ``values`` ``(seeds, points)``.

    The t-interval below :data:`BOOTSTRAP_MIN_SEEDS` seeds (a bootstrap over few seeds undercovers),
    the seed bootstrap from there on. Used for descriptions (a figure's band, a table's interval), not
    for verdicts. With one seed the interval is that seed's value. ``bounds`` clips it to the values
    the quantity can take (a rate's ``(0, 1)``: a t-interval can reach past them).
    """
    values = np.asarray(values, dtype=np.float64)
    n = values.shape[0]
    if n == 1:
        return values[0].copy(), values[0].copy()
    if n < BOOTSTRAP_MIN_SEEDS:
        half = t_half_width(values)
        lo, hi = values.mean(axis=0) - half, values.mean(axis=0) + half
        return (lo, hi) if bounds is None else (np.clip(lo, *bounds), np.clip(hi, *bounds))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.shape[0], size=(n_boot, values.shape[0]))
    means = values[idx].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - CONFIDENCE) / 2, 1 - (1 - CONFIDENCE) / 2], axis=0)
    return lo, hi


def iqm(values: np.ndarray) -> float:
    """Interquartile mean (rliable's robust aggregate): the mean of the middle 50 % of all values.

    >>> iqm(np.array([[0.0, 1.0], [2.0, 100.0]]))
    1.5
    """
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(values, dtype=np.float64).ravel(), 0.25))


def stratified_interval(values: np.ndarray, statistic, n_boot: int = N_BOOTSTRAP, seed: int = 0
                        ) -> tuple[float, float]:
    """Stratified seed-bootstrap interval of ``statistic(values)`` for ``values`` ``(seeds, strata)``.

    As rliable's ``StratifiedBootstrap``: each replicate resamples the seeds independently within every
    stratum (column). With one seed the interval is the statistic itself.
    """
    values = np.asarray(values, dtype=np.float64)
    n, strata = values.shape
    rng = np.random.default_rng(seed)
    cols = np.arange(strata)[None, :]
    stats = np.array([statistic(values[rng.integers(0, n, size=(n, strata)), cols]) for _ in range(n_boot)])
    lo, hi = np.quantile(stats, [(1 - CONFIDENCE) / 2, 1 - (1 - CONFIDENCE) / 2])
    return float(lo), float(hi)


@dataclass(frozen=True)
class PairedDifference:
    """Paired per-seed differences ``a - b`` summarized with a t-interval (correct coverage at few seeds)."""

    mean: float
    """Mean over seeds of ``a_i - b_i``."""
    ci95: tuple[float, float]
    """Student-t 95 % interval of that mean (n - 1 degrees of freedom); NaN with one seed."""
    base: float
    """Mean of ``b`` over seeds."""
    seeds: int
    """Pairs."""
    verdict: str
    """``lower``, ``higher`` or ``tie`` (:func:`verdict`); ``undecided`` with fewer than 2 seeds."""

    @property
    def relative(self) -> float:
        """``mean / base`` (-0.3: a is 30 % below b); NaN when b is 0."""
        return self.mean / self.base if self.base else math.nan

    @property
    def relative_ci95(self) -> tuple[float, float]:
        """The interval divided by ``base`` (the baseline's mean taken as known)."""
        if not self.base:
            return (math.nan, math.nan)
        return (self.ci95[0] / self.base, self.ci95[1] / self.base)

    def to_dict(self) -> dict:
        """JSON form."""
        return {"mean": self.mean, "ci95": list(self.ci95), "base": self.base, "seeds": self.seeds,
                "verdict": self.verdict, "relative": self.relative, "relative_ci95": list(self.relative_ci95)}


def t_critical(n: int) -> float:
    """The two-sided :data:`CONFIDENCE` point of Student's t for ``n`` seeds (``n - 1`` degrees of freedom).

    >>> round(t_critical(4), 3)
    3.182
    """
    from scipy.stats import t

    return float(t.ppf(0.5 + CONFIDENCE / 2, n - 1))


def t_half_width(values: np.ndarray) -> np.ndarray:
    """Half-width of the t-interval of the mean over axis 0 of ``values`` (n >= 2 rows)."""
    n = values.shape[0]
    return t_critical(n) * values.std(axis=0, ddof=1) / math.sqrt(n)


def paired_t(a: np.ndarray, b: np.ndarray) -> PairedDifference:
    """The paired t-interval of ``mean(a - b)`` over seeds ``(seeds,)``.

    A percentile bootstrap over few seeds has few distinct resamples and undercovers; the t-interval
    has its stated coverage for normal differences at any n (``tests/training/test_seed_stats.py``
    checks it by simulation at 2, 4, 8 and 16 seeds).

    >>> d = paired_t(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0]))
    >>> round(d.mean, 3), [round(x, 3) for x in d.ci95], d.verdict
    (2.0, [-0.484, 4.484], 'tie')
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"need two (seeds,) arrays of one shape, got {a.shape} and {b.shape}")
    d = a - b
    n, mean = len(d), float(d.mean()) if len(d) else math.nan
    if n < 2:
        base = float(b.mean()) if n else math.nan
        return PairedDifference(mean, (math.nan, math.nan), base, n, "undecided")
    half = float(t_half_width(d))
    lo, hi = mean - half, mean + half
    return PairedDifference(mean, (lo, hi), float(b.mean()), n, verdict(lo, hi))
