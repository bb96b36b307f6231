"""Seed-level statistics for the paper's claims: paired effects, verdicts and power (one engine).

An RL result is a sample of seeds, not of episodes: the episodes of one seed share its networks, so
pooling them as if independent (a Wilson interval over all episodes) claims more certainty than the
experiment has, and such a verdict can flip on another machine. Here every interval is over
**seeds**, **paired**: seed ``i`` of both variants shares its initial weights and its evaluation
episodes. Each seed's value is first pooled over the strata (the mean over traffic densities), so a
seed's correlation across densities is kept whole; the difference's interval is the paired
t-interval of those per-seed differences at every n, and the relative change's is the paired Fieller
interval of the ratio of the two means (exact for normal per-seed values, right for a negative base).
Verdict words come only from these intervals; a value that is not a number, or differences without
any spread between seeds, make the verdict ``undecided`` (with the reason), never ``tie``.

The intervals hold **conditional on the evaluation episodes**: every agent drives the same episode
seeds, so they say how a variant would fare on other training seeds, not on other traffic scenarios.
Their coverage, simulated for normal, heavy-tailed and skewed collision-rate data, is in
``docs/reproduce.md`` (``tests/training/test_interval_coverage.py`` checks it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

CONFIDENCE = 0.95
"""Coverage of every interval."""
N_BOOTSTRAP = 10_000
"""Bootstrap replicates of a descriptive interval with no closed form (an IQM's; :func:`seed_interval`)."""
METHOD = "paired t"
"""How every difference's interval is made: the t-interval of the per-seed differences (n - 1 df)."""
RELATIVE_METHOD = "paired Fieller"
"""How every relative change's interval is made (:func:`fieller_relative`)."""
SPREAD_RTOL = 1e-9
"""Per-seed differences whose spread is below this share of the values' size have none (rounding aside)."""
CONDITIONING = ("conditional on the evaluation episodes: every agent drives the same episode seeds, so "
                "the interval speaks for other training seeds on these scenarios, not for new scenarios")
"""The sentence every paired report carries about what its intervals hold for."""


@dataclass(frozen=True)
class Effect:
    """How variant ``a`` compares with variant ``b`` on one endpoint, over seeds."""

    estimate: float
    """Relative change ``(pooled(a) - pooled(b)) / |pooled(b)|`` (-0.2: a is 20 % lower); NaN at a zero
    base."""
    ci95: tuple[float, float]
    """Its paired Fieller interval (:func:`fieller_relative`); ``(-inf, inf)`` where the base's own
    interval holds 0 (no bounded interval exists), NaN with a reason where undecided."""
    difference: float
    """``pooled(a) - pooled(b)``, in the endpoint's units."""
    difference_ci95: tuple[float, float]
    """Its paired t-interval over seeds."""
    seeds: int
    """Paired seeds the comparison rests on."""
    verdict: str
    """``lower``, ``higher``, ``tie`` (the interval of the difference holds 0) or ``undecided``."""
    method: str = METHOD
    """How the difference's interval was made."""
    relative_method: str = RELATIVE_METHOD
    """How the relative change's interval was made."""
    reason: str | None = None
    """Why the verdict is ``undecided`` (None otherwise)."""
    a_values: tuple[float, ...] = ()
    """Per-seed value of ``a`` (pooled over strata), in seed order: the interval is recomputed from
    these and ``b_values`` alone (:func:`recompute`)."""
    b_values: tuple[float, ...] = ()
    """Per-seed value of ``b``."""


def pooled(values: np.ndarray) -> np.ndarray:
    """Mean over strata of the mean over seeds; ``values`` is ``(..., seeds, strata)``."""
    return values.mean(axis=-2).mean(axis=-1)


def paired_effect(a: np.ndarray, b: np.ndarray) -> Effect:
    """Compare ``a`` with ``b``: per-seed, per-stratum values, ``(seeds, strata)``, row i paired.

    Each seed's values are averaged over its strata first (a seed effect shared across densities stays
    one seed's), then :func:`paired_t` and :func:`fieller_relative` of the per-seed values.

    Args:
        a: the endpoint of variant a (e.g. the collision rate per seed and density).
        b: the same for variant b, with the same seeds in the same rows.

    Returns:
        The effect, its intervals, the verdict and the per-seed values.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[0] < 2:
        raise ValueError(f"need two (seeds >= 2, strata) arrays of one shape, got {a.shape} and {b.shape}")
    d = paired_t(a.mean(axis=1), b.mean(axis=1))
    return Effect(d.relative, d.relative_ci95, d.mean, d.ci95, d.seeds, d.verdict, reason=d.reason,
                  a_values=d.a_values, b_values=d.b_values)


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


def mean_interval(values: np.ndarray, bounds: tuple[float, float] | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """95 % t-interval of the mean over seeds of each column of ``values`` ``(seeds, points)``.

    Used for descriptions (a figure's band, a table's interval), not for verdicts. With one seed the
    interval is that seed's value. ``bounds`` clips it to the values the quantity can take (a rate's
    ``(0, 1)``: a t-interval can reach past them).
    """
    values = np.asarray(values, dtype=np.float64)
    if values.shape[0] == 1:
        return values[0].copy(), values[0].copy()
    half = t_half_width(values)
    lo, hi = values.mean(axis=0) - half, values.mean(axis=0) + half
    return (lo, hi) if bounds is None else (np.clip(lo, *bounds), np.clip(hi, *bounds))


def iqm(values: np.ndarray) -> float:
    """Interquartile mean (rliable's robust aggregate): the mean of the middle 50 % of all values.

    >>> iqm(np.array([[0.0, 1.0], [2.0, 100.0]]))
    1.5
    """
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(values, dtype=np.float64).ravel(), 0.25))


def seed_interval(values: np.ndarray, statistic, n_boot: int = N_BOOTSTRAP, seed: int = 0
                  ) -> tuple[float, float]:
    """Percentile seed-bootstrap interval of ``statistic(values)`` for ``values`` ``(seeds, strata)``.

    Each replicate resamples **whole seeds** (rows): a seed's values across the strata stay together,
    as they are correlated through its networks (resampling within each stratum independently, as
    rliable's stratified bootstrap does, broke that and covered 66 % at 20 seeds, docs/reproduce.md).
    Descriptive only (an IQM has no closed-form interval); it undercovers at few seeds, like every
    percentile bootstrap.
    """
    values = np.asarray(values, dtype=np.float64)
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, values.shape[0], size=(n_boot, values.shape[0]))
    stats = np.array([statistic(values[r]) for r in rows])
    lo, hi = np.quantile(stats, [(1 - CONFIDENCE) / 2, 1 - (1 - CONFIDENCE) / 2])
    return float(lo), float(hi)


@dataclass(frozen=True)
class PairedDifference:
    """Paired per-seed differences ``a - b`` summarized with a t-interval (correct coverage at few seeds)."""

    mean: float
    """Mean over seeds of ``a_i - b_i``."""
    ci95: tuple[float, float]
    """Student-t 95 % interval of that mean (n - 1 degrees of freedom); NaN when undecided."""
    base: float
    """Mean of ``b`` over seeds."""
    seeds: int
    """Pairs."""
    verdict: str
    """``lower``, ``higher`` or ``tie`` (:func:`verdict`); ``undecided`` with fewer than 2 seeds, a value
    that is not a number, or no spread between seeds (``reason`` says which)."""
    reason: str | None = None
    """Why the verdict is ``undecided`` (None otherwise)."""
    a_values: tuple[float, ...] = field(default=(), repr=False)
    """The per-seed values of ``a`` the interval was computed from, in seed order."""
    b_values: tuple[float, ...] = field(default=(), repr=False)
    """Those of ``b``."""

    @property
    def relative(self) -> float:
        """``mean / |base|`` (-0.3: a is 30 % below b); NaN when b is 0."""
        return self.mean / abs(self.base) if self.base else math.nan

    @property
    def relative_ci95(self) -> tuple[float, float]:
        """The paired Fieller interval of the relative change (:func:`fieller_relative`)."""
        if self.reason is not None or len(self.a_values) < 2:
            return (math.nan, math.nan)
        return fieller_relative(np.array(self.a_values), np.array(self.b_values))

    def to_dict(self) -> dict:
        """JSON form, with the per-seed values (:func:`recompute` makes the interval again from it)."""
        return {"mean": self.mean, "ci95": list(self.ci95), "base": self.base, "seeds": self.seeds,
                "verdict": self.verdict, "reason": self.reason, "method": METHOD,
                "relative": self.relative, "relative_ci95": list(self.relative_ci95),
                "relative_method": RELATIVE_METHOD, "a": list(self.a_values), "b": list(self.b_values)}


def recompute(entry: dict) -> PairedDifference:
    """A report's comparison made again from its JSON alone: its per-seed values ``a`` and ``b``.

    Every report's JSON (``shields.json``, ``headline.json``, ``iterate.json``, the oracle-signal arms)
    stores, for each comparison, the per-seed values in keys ``a_values`` and ``b_values`` (or ``a`` and
    ``b``), in seed order.

    >>> entry = {"a": [0.03, 0.02, 0.04], "b": [0.05, 0.04, 0.05]}
    >>> d = recompute(entry)
    >>> round(d.mean, 4), [round(x, 4) for x in d.ci95], d.verdict
    (-0.0167, [-0.031, -0.0023], 'lower')
    """
    a, b = (entry[f"{k}_values"] if f"{k}_values" in entry else entry[k] for k in ("a", "b"))
    return paired_t(np.array(a, dtype=np.float64), np.array(b, dtype=np.float64))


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


def undecided_reason(a: np.ndarray, b: np.ndarray) -> str | None:
    """Why paired per-seed values ``a``, ``b`` ``(seeds,)`` support no interval (None if they do)."""
    if len(a) < 2:
        return f"{len(a)} seed: an interval over seeds needs at least 2"
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return "a seed's value is not a number (NaN or infinite): that seed failed to evaluate"
    if np.ptp(a - b) <= SPREAD_RTOL * float(np.max(np.abs(np.concatenate([a, b])))):
        return ("no spread between seeds: every seed differs by exactly the same amount, so their "
                "scatter cannot be measured (the same agent given twice, or a deterministic endpoint)")
    return None


def paired_t(a: np.ndarray, b: np.ndarray) -> PairedDifference:
    """The paired t-interval of ``mean(a - b)`` over seeds ``(seeds,)``.

    A percentile bootstrap over few seeds has few distinct resamples and undercovers; the t-interval
    has its stated coverage for normal differences at any n, and close to it for heavy-tailed and
    skewed ones (``tests/training/test_interval_coverage.py``).

    >>> d = paired_t(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0]))
    >>> round(d.mean, 3), [round(x, 3) for x in d.ci95], d.verdict
    (2.0, [-0.484, 4.484], 'tie')
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"need two (seeds,) arrays of one shape, got {a.shape} and {b.shape}")
    values = {"a_values": tuple(float(x) for x in a), "b_values": tuple(float(x) for x in b)}
    n = len(a)
    mean = float((a - b).mean()) if n else math.nan
    base = float(b.mean()) if n else math.nan
    reason = undecided_reason(a, b)
    if reason is not None:
        return PairedDifference(mean, (math.nan, math.nan), base, n, "undecided", reason, **values)
    lo, hi = (float(x) for x in t_bounds(a, b))
    return PairedDifference(mean, (lo, hi), base, n, verdict(lo, hi), **values)


def t_bounds(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paired t-interval bounds of ``mean(a - b)``, seeds on the last axis (any leading axes: replicates).

    The arithmetic of :func:`paired_t`, vectorized for simulations (:mod:`.coverage`).
    """
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    n = d.shape[-1]
    mean = d.mean(axis=-1)
    half = t_critical(n) * d.std(axis=-1, ddof=1) / math.sqrt(n)
    return mean - half, mean + half


def fieller_relative(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Paired Fieller interval of the relative change ``(mean(a) - mean(b)) / |mean(b)|`` over seeds.

    The set of ratios ``r = mu_a / mu_b`` with ``(a_bar - r b_bar)^2 <= t^2 var(a_bar - r b_bar)`` (the
    paired t-test of ``a - r b`` accepts), then ``sign(b_bar) (r - 1)``, so a negative base (returns)
    keeps its bounds in order and "lower" still means lower. Exact coverage for normal per-seed values;
    it holds 0 exactly when the difference's t-interval holds 0, so both agree on the verdict. Where the
    base's own interval holds 0 the set is unbounded: ``(-inf, inf)``.

    >>> lo, hi = fieller_relative(np.array([0.03, 0.02, 0.04, 0.03]), np.array([0.05, 0.04, 0.05, 0.05]))
    >>> round(lo, 3), round(hi, 3)
    (-0.589, -0.188)
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if undecided_reason(a, b) is not None:
        return (math.nan, math.nan)
    lo, hi = fieller_bounds(a, b)
    return (float(lo), float(hi))


def fieller_bounds(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fieller_relative`'s bounds, seeds on the last axis (any leading axes: replicates)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n = a.shape[-1]
    am, bm = a.mean(axis=-1), b.mean(axis=-1)
    s_aa, s_bb = a.var(axis=-1, ddof=1), b.var(axis=-1, ddof=1)
    s_ab = ((a - am[..., None]) * (b - bm[..., None])).sum(axis=-1) / (n - 1)
    v = t_critical(n) ** 2 / n
    qa, qb, qc = bm * bm - v * s_bb, -2.0 * (am * bm - v * s_ab), am * am - v * s_aa
    disc = qb * qb - 4.0 * qa * qc
    bounded = (qa > 0.0) & (disc >= 0.0)
    root, denom = np.sqrt(np.where(bounded, disc, 0.0)), np.where(bounded, 2.0 * qa, 1.0)
    r_lo, r_hi = (-qb - root) / denom, (-qb + root) / denom
    lo = np.where(bm > 0, r_lo - 1.0, 1.0 - r_hi)
    hi = np.where(bm > 0, r_hi - 1.0, 1.0 - r_lo)
    return np.where(bounded, lo, -np.inf), np.where(bounded, hi, np.inf)


def p_value(d: PairedDifference) -> float:
    """Two-sided p-value of the paired t-test behind ``d`` (1.0 where it is undecided: nothing to reject).

    It is below ``1 - CONFIDENCE`` exactly when ``d.ci95`` excludes 0.
    """
    from scipy.stats import t

    own = getattr(d, "two_sided_p", None)  # an interval of another kind (paired by episode) inverts its own
    if own is not None:
        return own()
    if d.reason is not None or d.seeds < 2:
        return 1.0
    diff = np.array(d.a_values) - np.array(d.b_values)
    se = float(diff.std(ddof=1)) / math.sqrt(d.seeds)
    return float(2.0 * t.sf(abs(d.mean) / se, d.seeds - 1))


def holm(diffs: list[PairedDifference], alpha: float = 1 - CONFIDENCE) -> list[str]:
    """Holm-adjusted verdicts of one family of comparisons: the family-wise error is at most ``alpha``.

    Holm's step-down: the comparisons sorted by p-value, the i-th smallest (from 0) is rejected while
    every earlier one was and ``p <= alpha / (m - i)``. A rejected comparison keeps its direction
    (``lower``/``higher``), the rest are ``tie``; an undecided one stays ``undecided``. With one
    comparison it is the unadjusted verdict.

    >>> ds = [paired_t(np.array(a), np.zeros(4)) for a in ([0.3, 0.1, 0.5, 0.4], [0.4, 0.1, 0.5, 0.3])]
    >>> [d.verdict for d in ds], holm(ds)
    (['higher', 'higher'], ['tie', 'tie'])
    """
    adjusted = holm_adjust([p_value(d) for d in diffs], [d.mean for d in diffs], alpha)
    return ["undecided" if d.verdict == "undecided" else w for d, w in zip(diffs, adjusted, strict=True)]


def holm_adjust(p_values: list[float], means: list[float], alpha: float = 1 - CONFIDENCE) -> list[str]:
    """Holm's step-down on p-values: ``lower``/``higher`` (each mean's sign) where rejected, else ``tie``.

    >>> holm_adjust([0.001, 0.03, 0.04], [-1.0, 2.0, -3.0])
    ['lower', 'tie', 'tie']
    """
    m = len(p_values)
    out = ["tie"] * m
    for rank, i in enumerate(sorted(range(m), key=lambda k: p_values[k])):
        if not p_values[i] <= alpha / (m - rank):
            break
        out[i] = "lower" if means[i] < 0 else "higher"
    return out


def episode_paired(a: np.ndarray, b: np.ndarray) -> PairedDifference:
    """One agent (or policy), two shields or settings, paired **by evaluation episode** ``(episodes,)``.

    Episode ``i`` of ``a`` and of ``b`` is the same episode seed, so the paired t-interval over episodes
    is valid for these episodes' population of scenarios, **conditional on the agent**: it says nothing
    about other training seeds (the common case of a user's own single policy). Collisions are 0/1 per
    episode; with hundreds of episodes the t-interval of their paired differences is the usual
    large-sample interval (McNemar's setting).

    >>> d = episode_paired(np.array([0, 1, 0, 0] * 50), np.array([1, 1, 0, 0] * 50))
    >>> round(d.mean, 3), d.verdict
    (-0.25, 'lower')
    """
    return paired_t(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
