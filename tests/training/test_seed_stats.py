"""Seed-level statistics: the paired t-interval finds a known effect, ties where there is none, the
Fieller interval is right for negative bases, edge cases are undecided, Holm adjusts a family, a report's
interval is recomputed from its values, and the power computation matches the textbook."""

from __future__ import annotations

import numpy as np
import pytest

from safelane.training.reports.seed_stats import (
    episode_paired,
    episodes_to_threshold,
    fieller_relative,
    holm,
    normalized_auc,
    p_value,
    paired_effect,
    paired_sd,
    paired_t,
    power,
    recompute,
    seed_interval,
    seeds_for_power,
    verdict,
)


def synthetic(rng, seeds, effect, strata=5, base=0.06, seed_sd=0.012, noise=0.004):
    """Collision rates per seed and density: a shared seed effect (pairing), then the variants."""
    seed_term = rng.normal(0.0, seed_sd, (seeds, 1))
    density = np.linspace(0.8, 1.2, strata)[None, :] * base
    b = density + seed_term + rng.normal(0.0, noise, (seeds, strata))
    a = density * (1 + effect) + seed_term + rng.normal(0.0, noise, (seeds, strata))
    return np.clip(a, 0, 1), np.clip(b, 0, 1)


def test_a_known_reduction_is_found_with_its_size():
    a, b = synthetic(np.random.default_rng(0), seeds=12, effect=-0.4)
    e = paired_effect(a, b)
    assert e.verdict == "lower" and e.difference_ci95[1] < 0
    assert e.ci95[0] < -0.4 < e.ci95[1] and e.seeds == 12


def test_no_effect_is_a_tie_at_about_the_stated_rate():
    rng = np.random.default_rng(1)
    verdicts = [paired_effect(*synthetic(rng, seeds=10, effect=0.0)).verdict for _ in range(400)]
    ties = verdicts.count("tie") / len(verdicts)
    assert 0.92 <= ties <= 0.98, ties  # nominal 0.95
    assert verdicts.count("lower") and verdicts.count("higher")  # both sides err alike


def test_pairing_is_what_makes_a_small_effect_visible():
    a, b = synthetic(np.random.default_rng(2), seeds=8, effect=-0.2, seed_sd=0.03, noise=0.001)
    paired = paired_effect(a, b)
    unpaired = paired_effect(a, b[::-1].copy())  # seeds shuffled: the pairing is lost
    assert paired.verdict == "lower" and unpaired.verdict == "tie"


def test_the_interval_is_reproducible_and_the_inputs_are_checked():
    a, b = synthetic(np.random.default_rng(3), seeds=5, effect=-0.1)
    assert paired_effect(a, b) == paired_effect(a, b)
    with pytest.raises(ValueError):
        paired_effect(a[:1], b[:1])
    with pytest.raises(ValueError):
        paired_effect(a, b[:, :3])


@pytest.mark.parametrize("lo, hi, word", [(-0.3, -0.01, "lower"), (0.01, 0.2, "higher"), (-0.1, 0.1, "tie"),
                                          (-0.2, 0.0, "tie"), (0.0, 0.0, "tie")])
def test_verdict_words_follow_the_interval(lo, hi, word):
    assert verdict(lo, hi) == word


def test_power_on_a_worked_example():
    # baseline 5 % collisions, detect a 20 % reduction (0.01) when per-seed differences scatter by 0.01:
    # Cohen's d = 1, so 10 pairs give 80 % power (the paired-t table value); 3 seeds give far less.
    assert seeds_for_power(0.2 * 0.05, 0.01) == 10
    assert power(3, 0.01, 0.01) < 0.3 < power(10, 0.01, 0.01)
    assert seeds_for_power(0.01, 0.02) > seeds_for_power(0.01, 0.01)  # noisier seeds need more of them
    a, b = np.array([[0.1, 0.2], [0.3, 0.2], [0.2, 0.2]]), np.zeros((3, 2))
    assert paired_sd(a, b) == pytest.approx(np.std([0.15, 0.25, 0.2], ddof=1))


def test_learning_speed_measures():
    curves = np.array([[-100.0, -50.0, 0.0], [-100.0, -100.0, -60.0]])
    assert normalized_auc(curves, -100.0, 0.0).tolist() == pytest.approx([0.5, 40 / 300])
    assert episodes_to_threshold(curves, np.array([100, 200, 300]), -55.0).tolist() == [200.0, np.inf]


@pytest.mark.parametrize("seeds", [2, 4, 8, 16])
def test_the_paired_t_interval_has_its_stated_coverage_at_few_seeds(seeds):
    """Simulated paired experiments with a known mean difference: the 95 % interval holds it ~95 % of the
    time at every n (a percentile bootstrap over 4 seeds holds it far less often)."""
    rng = np.random.default_rng(seeds)
    trials, truth = 4000, 0.3
    covered = 0
    for _ in range(trials):
        base = rng.normal(1.0, 1.0, seeds)                    # per-seed variance, shared by the pair
        other = base + truth + rng.normal(0.0, 0.5, seeds)    # the paired difference ~ N(0.3, 0.5^2)
        lo, hi = paired_t(other, base).ci95
        covered += lo <= truth <= hi
    assert abs(covered / trials - 0.95) < 0.015, covered / trials


def test_a_whole_seed_bootstrap_keeps_a_seeds_densities_together():
    """The stratified bootstrap resampled each density's seeds independently: with a seed effect shared
    across densities that shrinks the spread of the mean (its interval covered 62 % at 20 seeds)."""
    rng = np.random.default_rng(7)
    covered = 0
    for _ in range(200):
        values = rng.normal(0.0, 1.0, (20, 1)) + rng.normal(0.0, 0.1, (20, 5))   # a seed effect shared
        lo, hi = seed_interval(values, np.mean, n_boot=400, seed=1)
        covered += lo <= 0.0 <= hi
    assert covered / 200 > 0.88, covered / 200   # a percentile bootstrap of 20 seeds: a little under 95 %


@pytest.mark.parametrize("seeds", [2, 4, 8, 16])
def test_the_reports_interval_has_its_stated_coverage_at_few_seeds(seeds):
    """paired_effect, as the reproduce report calls it, on (seeds, 5 densities) tables with a known pooled
    difference: its interval holds the truth ~95 % of the time at every n, so a verdict at few seeds is
    no more confident than the seeds allow."""
    rng = np.random.default_rng(100 + seeds)
    trials, truth = 1500, 0.02
    covered = 0
    for _ in range(trials):
        seed_effect = rng.normal(0.0, 0.03, (seeds, 1))                     # a seed's networks
        base = 0.1 + seed_effect + rng.normal(0.0, 0.01, (seeds, 5))
        other = base + truth + rng.normal(0.0, 0.02, (seeds, 1)) + rng.normal(0.0, 0.01, (seeds, 5))
        e = paired_effect(other, base)
        covered += e.difference_ci95[0] <= truth <= e.difference_ci95[1]
    assert e.method == "paired t"
    assert abs(covered / trials - 0.95) < 0.02, covered / trials


def test_the_four_seed_example_of_the_issue_is_a_tie():
    """Per-seed differences -300, -200, 0, -100 in episodes to a return: the bootstrap said "faster"."""
    both, handcrafted = np.array([[200.0], [300.0], [500.0], [400.0]]), np.array([[500.0]] * 4)
    e = paired_effect(both, handcrafted)
    assert e.verdict == "tie" and e.method == "paired t"
    assert e.difference_ci95 == pytest.approx((-355.4, 55.4), abs=0.1)


def test_many_seeds_use_the_paired_t_interval_too():
    rng = np.random.default_rng(3)
    a, b = rng.normal(0.0, 1.0, (24, 3)), rng.normal(0.0, 1.0, (24, 3))
    e = paired_effect(a, b)
    assert e.method == "paired t"
    assert e.difference_ci95 == pytest.approx(paired_t(a.mean(axis=1), b.mean(axis=1)).ci95)


def test_one_seed_decides_nothing():
    d = paired_t(np.array([0.1]), np.array([0.2]))
    assert d.verdict == "undecided" and np.isnan(d.ci95[0]) and "2" in d.reason


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_seed_that_is_not_a_number_is_undecided_not_a_tie(bad):
    a, b = np.array([0.02, bad, 0.03, 0.025]), np.array([0.05, 0.04, 0.05, 0.045])
    d = paired_t(a, b)
    assert d.verdict == "undecided" and "not a number" in d.reason
    e = paired_effect(a[:, None], b[:, None])
    assert e.verdict == "undecided" and e.reason == d.reason and np.isnan(e.ci95[0])


def test_no_spread_between_seeds_is_undecided_with_a_reason():
    """Two seeds that differ by exactly the same amount: a zero-width interval would be a certain
    "lower"."""
    d = paired_t(np.array([0.03, 0.04]), np.array([0.05, 0.06]))
    assert d.verdict == "undecided" and "no spread" in d.reason and np.isnan(d.ci95[0])
    assert holm([d]) == ["undecided"] and p_value(d) == 1.0


def test_the_relative_interval_is_fieller_and_agrees_with_the_difference():
    a, b = np.array([0.03, 0.02, 0.04, 0.03]), np.array([0.05, 0.04, 0.05, 0.05])
    lo, hi = fieller_relative(a, b)
    # the set of ratios r whose paired t-test of a - r b accepts, found by a scan
    from scipy.stats import t

    rs = np.linspace(0.0, 2.0, 20001)
    accept = [r for r in rs if abs((a - r * b).mean()) <= t.ppf(0.975, 3) * (a - r * b).std(ddof=1) / 2]
    assert (lo, hi) == pytest.approx((min(accept) - 1, max(accept) - 1), abs=2e-4)
    d = paired_t(a, b)
    assert d.relative_ci95 == pytest.approx((lo, hi)) and (hi < 0) == (d.verdict == "lower")


def test_a_negative_base_keeps_the_bounds_in_order_and_the_direction():
    """Returns are negative: a = -60 against b = -70 is higher, by about 14 % of |b|."""
    rng = np.random.default_rng(4)
    b = -70.0 + rng.normal(0.0, 2.0, 8)
    a = b + 10.0 + rng.normal(0.0, 1.0, 8)
    d = paired_t(a, b)
    lo, hi = d.relative_ci95
    assert d.verdict == "higher" and 0 < lo < d.relative < hi
    assert d.relative == pytest.approx(d.mean / abs(d.base))
    flipped = paired_t(-a, -b)   # the same comparison on a positive scale: a is lower
    assert flipped.relative_ci95 == pytest.approx((-hi, -lo))


def test_a_base_whose_interval_holds_zero_gives_an_unbounded_relative_interval():
    a, b = np.array([0.5, 0.7, 0.6, 0.4]), np.array([0.1, -0.2, 0.15, -0.05])
    assert fieller_relative(a, b) == (-np.inf, np.inf)


def test_holm_adjusts_a_family_and_leaves_one_comparison_alone():
    rng = np.random.default_rng(5)
    ds = [paired_t(rng.normal(0.3, 0.5, 8), np.zeros(8)) for _ in range(6)]
    adjusted = holm(ds)
    assert holm(ds[:1]) == [ds[0].verdict]
    assert all(w in ("tie", v) for w, v in zip(adjusted, [d.verdict for d in ds], strict=True))
    from scipy.stats import ttest_rel

    for d in ds:   # the p-value is scipy's paired t-test's
        assert p_value(d) == pytest.approx(ttest_rel(d.a_values, d.b_values).pvalue, rel=1e-9)
    # family-wise: under no effect at all, a family of 5 gets any verdict in about 5 % of families
    rng = np.random.default_rng(6)
    any_verdict = sum(any(w != "tie" for w in holm([paired_t(rng.normal(0, 1, 6), np.zeros(6))
                                                     for _ in range(5)])) for _ in range(2000))
    assert any_verdict / 2000 < 0.065, any_verdict / 2000


def test_a_comparison_is_recomputed_from_its_json_alone():
    import json

    rng = np.random.default_rng(8)
    a, b = rng.normal(0.04, 0.01, (6, 5)), rng.normal(0.05, 0.01, (6, 5))
    from dataclasses import asdict

    e = json.loads(json.dumps(asdict(paired_effect(a, b))))
    again = recompute(e)
    assert again.ci95 == pytest.approx(tuple(e["difference_ci95"]), rel=1e-12)
    assert again.relative_ci95 == pytest.approx(tuple(e["ci95"]), rel=1e-12)
    d = json.loads(json.dumps(paired_t(a.mean(axis=1), b.mean(axis=1)).to_dict()))
    assert recompute(d).ci95 == pytest.approx(tuple(d["ci95"]), rel=1e-12)


def test_one_agent_is_compared_paired_by_episode():
    rng = np.random.default_rng(9)
    base = rng.random(2000) < 0.06
    other = base & (rng.random(2000) > 0.3)          # the other shield avoids 30 % of those collisions
    d = episode_paired(other.astype(float), base.astype(float))
    assert d.verdict == "lower" and d.seeds == 2000 and d.ci95[0] < d.mean < d.ci95[1] < 0
