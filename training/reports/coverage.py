"""How often the engine's intervals hold the truth: simulated paired experiments of known effect.

Each generator draws ``reps`` experiments of ``seeds`` paired seeds over five traffic densities, with a
**seed effect shared across the densities** (a seed's networks make it better or worse everywhere) and
correlated between the two variants (they share initial weights), then pools each seed over the
densities as the reports do. :func:`coverage` runs :func:`~.seed_stats.t_bounds` (differences) and
:func:`~.seed_stats.fieller_bounds` (relative changes) on them and counts how often the interval holds
the true effect, and on which side it misses.

The generators (``normal``, ``t3``, ``skewed``) follow the statistics review of issue 39: ``skewed`` is
collision rates of about 5 % over 1,000 episodes a seed (200 per density, binomial), each seed's rate
scaled by a log-normal seed effect of standard deviation ``seed_sd`` (0.01 to 0.03 in rate units), the
variant 30 % lower.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safelane.training.reports.seed_stats import fieller_bounds, t_bounds

DENSITIES = np.array([0.4, 0.7, 1.0, 1.3, 1.6])
"""Each density's multiple of a seed's rate (mean 1): five strata."""
GENERATORS = ("normal", "t3", "skewed")
"""The simulated regimes."""
SEEDS = (2, 4, 8, 16, 20, 32)
"""The numbers of seeds the coverage goal is checked at."""
REGIMES = (("normal", 2.0), ("t3", 2.0), ("skewed", 0.01), ("skewed", 0.03))
"""``(generator, seed_sd)`` of every simulated regime (docs/reproduce.md, the test and the benchmark)."""


@dataclass(frozen=True)
class Cell:
    """One regime at one number of seeds: coverage and the two tails."""

    generator: str
    """Which generator."""
    seed_sd: float
    """Its seed effect's standard deviation (``skewed``: in rate units; else relative to the noise)."""
    seeds: int
    """Paired seeds per experiment."""
    quantity: str
    """``difference`` or ``relative``."""
    coverage: float
    """Share of experiments whose interval holds the truth."""
    below: float
    """Share whose interval lies wholly below the truth (the upper tail's error)."""
    above: float
    """Share whose interval lies wholly above it."""


def draw(generator: str, rng: np.random.Generator, reps: int, seeds: int, seed_sd: float = 0.03,
         correlation: float = 0.5) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``reps`` paired experiments: per-seed pooled values ``a``, ``b`` ``(reps, seeds)``, and the truth.

    Returns:
        ``(a, b, difference, relative)``: the true ``mu_a - mu_b`` and ``(mu_a - mu_b) / |mu_b|``.
    """
    a, b, difference, relative = draw_cells(generator, rng, reps, seeds, seed_sd, correlation)
    return a.mean(axis=-1), b.mean(axis=-1), difference, relative


def draw_cells(generator: str, rng: np.random.Generator, reps: int, seeds: int, seed_sd: float = 0.03,
               correlation: float = 0.5) -> tuple[np.ndarray, np.ndarray, float, float]:
    """:func:`draw` before pooling: ``a``, ``b`` per seed and density ``(reps, seeds, densities)``."""
    z_b = rng.standard_normal((reps, seeds))
    z_a = correlation * z_b + np.sqrt(1.0 - correlation ** 2) * rng.standard_normal((reps, seeds))
    if generator == "skewed":
        rate, effect, per_density = 0.05, -0.3, 200
        s2 = np.log1p((seed_sd / rate) ** 2)          # log-normal seed effect of mean 1, sd seed_sd / rate

        def scale(z):
            return np.exp(np.sqrt(s2) * z - s2 / 2)[..., None] * DENSITIES

        p_a = np.minimum(rate * (1 + effect) * scale(z_a), 1.0)
        p_b = np.minimum(rate * scale(z_b), 1.0)
        a = rng.binomial(per_density, p_a) / per_density
        b = rng.binomial(per_density, p_b) / per_density
        return a, b, rate * effect, effect
    if generator not in ("normal", "t3"):
        raise ValueError(f"generator must be one of {', '.join(GENERATORS)}, got {generator!r}")
    base, effect = 10.0, -1.0

    def noise(shape):
        return rng.standard_normal(shape) if generator == "normal" else rng.standard_t(3, shape)

    cells = (reps, seeds, len(DENSITIES))
    b = base * DENSITIES + seed_sd * z_b[..., None] + noise(cells)
    a = (base + effect) * DENSITIES + seed_sd * z_a[..., None] + noise(cells)
    return a, b, effect, effect / base


def coverage(generator: str, seeds: int, reps: int = 20_000, seed: int = 0, seed_sd: float = 0.03
             ) -> list[Cell]:
    """The difference's and the relative change's :class:`Cell` for one regime and number of seeds."""
    a, b, difference, relative = draw(generator, np.random.default_rng(seed), reps, seeds, seed_sd)
    out = []
    for quantity, (lo, hi), truth in (("difference", t_bounds(a, b), difference),
                                      ("relative", fieller_bounds(a, b), relative)):
        below, above = float(np.mean(hi < truth)), float(np.mean(lo > truth))
        out.append(Cell(generator, seed_sd, seeds, quantity, 1.0 - below - above, below, above))
    return out
