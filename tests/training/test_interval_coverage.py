"""The engine's intervals hold their stated coverage, and each tail its 2.5 %, where docs/reproduce.md says.

Simulated paired experiments (:mod:`safelane.training.reports.coverage`): normal, t(3) and skewed binomial
collision rates with a seed effect shared across five densities, at 2 to 32 seeds, for differences and
relative changes. The goal is coverage within 1.5 points of 95 % and each tail within 1.5 points of
2.5 %; the cells where a method does not reach it are listed in docs/reproduce.md, and asserted here as
they are stated there.
"""

from __future__ import annotations

import pytest

from safelane.training.reports.coverage import REGIMES, SEEDS, coverage

REPS = 20_000
"""Monte-Carlo error of a tail share at 2.5 %: 0.11 points; of the coverage: 0.15 points."""


def within_goal(cell) -> bool:
    return (abs(cell.coverage - 0.95) <= 0.015 and abs(cell.below - 0.025) <= 0.015
            and abs(cell.above - 0.025) <= 0.015)


@pytest.mark.parametrize("generator, seed_sd", REGIMES)
def test_coverage_and_each_tail_meet_the_goal_except_where_the_docs_say(generator, seed_sd):
    for seeds in SEEDS:
        for cell in coverage(generator, seeds, reps=REPS, seed=seeds, seed_sd=seed_sd):
            where = f"{generator} sd={seed_sd} {seeds} seeds {cell.quantity}: {cell}"
            if cell.quantity == "relative" and seeds == 2:
                # stated: the Fieller interval at 2 seeds is conservative (about 98 %), never short
                assert cell.coverage >= 0.95 and max(cell.below, cell.above) <= 0.025, where
            elif cell.quantity == "relative" and generator == "skewed" and seeds == 4:
                assert cell.coverage >= 0.945 and max(cell.below, cell.above) <= 0.04, where
            elif cell.quantity == "difference" and generator == "skewed" and seed_sd == 0.03 and seeds >= 4:
                # stated: with the strongest skew the difference's upper bound is too low 3.5-4.5 % of the
                # time and its lower bound too high 1-1.5 %, at every n up to 32 (the total stays 95 %)
                assert abs(cell.coverage - 0.95) <= 0.015 and 0.03 <= cell.above <= 0.045, where
                assert 0.008 <= cell.below <= 0.02, where
            else:
                assert within_goal(cell), where


def test_the_skewed_generator_is_skewed_and_the_seed_effect_is_shared():
    import numpy as np
    from scipy.stats import skew

    from safelane.training.reports.coverage import draw

    a, b, difference, relative = draw("skewed", np.random.default_rng(0), 20_000, 4, seed_sd=0.03)
    assert relative == -0.3 and difference == pytest.approx(-0.015)
    assert skew(b.ravel()) > 1.0                               # rates of a log-normal seed effect
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.3       # the variants' seeds are paired
    assert abs(a.mean() / b.mean() - 0.7) < 0.01
