"""Seed-level statistics: the paired bootstrap finds a known effect, ties where there is none, and
the power computation matches the textbook."""

from __future__ import annotations

import numpy as np
import pytest

from safelane.training.reports.seed_stats import (
    episodes_to_threshold,
    normalized_auc,
    paired_effect,
    paired_sd,
    paired_t,
    power,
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
    e = paired_effect(a, b, n_boot=4000)
    assert e.verdict == "lower" and e.difference_ci95[1] < 0
    assert e.ci95[0] < -0.4 < e.ci95[1] and e.seeds == 12


def test_no_effect_is_a_tie_at_about_the_stated_rate():
    rng = np.random.default_rng(1)
    verdicts = [paired_effect(*synthetic(rng, seeds=10, effect=0.0), n_boot=2000, seed=i).verdict
                for i in range(200)]
    ties = verdicts.count("tie") / len(verdicts)
    assert 0.88 <= ties <= 1.0, ties  # nominal 0.95; a percentile bootstrap of 10 seeds runs a bit under
    assert verdicts.count("lower") and verdicts.count("higher") or ties > 0.97  # both sides err alike


def test_pairing_is_what_makes_a_small_effect_visible():
    a, b = synthetic(np.random.default_rng(2), seeds=8, effect=-0.2, seed_sd=0.03, noise=0.001)
    paired = paired_effect(a, b, n_boot=4000)
    unpaired = paired_effect(a, b[::-1].copy(), n_boot=4000)  # seeds shuffled: the pairing is lost
    assert paired.verdict == "lower" and unpaired.verdict == "tie"


def test_the_interval_is_reproducible_and_the_inputs_are_checked():
    a, b = synthetic(np.random.default_rng(3), seeds=5, effect=-0.1)
    assert paired_effect(a, b, n_boot=500, seed=7) == paired_effect(a, b, n_boot=500, seed=7)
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


def test_the_percentile_bootstrap_undercovers_at_four_seeds_where_the_t_interval_does_not():
    rng = np.random.default_rng(7)
    boot = t = 0
    for _ in range(400):
        base = rng.normal(1.0, 1.0, 4)
        other = base + 0.3 + rng.normal(0.0, 0.5, 4)
        lo, hi = paired_effect(other[:, None], base[:, None], n_boot=500, method="bootstrap").difference_ci95
        boot += lo <= 0.3 <= hi
        lo, hi = paired_t(other, base).ci95
        t += lo <= 0.3 <= hi
    assert boot / 400 < 0.90 < 0.93 < t / 400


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
    assert paired_effect(both, handcrafted, method="bootstrap").verdict == "lower"
    e = paired_effect(both, handcrafted)
    assert e.verdict == "tie" and e.method == "paired t"
    assert e.difference_ci95 == pytest.approx((-355.4, 55.4), abs=0.1)


def test_many_seeds_use_the_stratified_bootstrap():
    rng = np.random.default_rng(3)
    a, b = rng.normal(0.0, 1.0, (24, 3)), rng.normal(0.0, 1.0, (24, 3))
    assert paired_effect(a, b, n_boot=500).method == "stratified seed bootstrap"
    with pytest.raises(ValueError, match="method"):
        paired_effect(a, b, method="z")


def test_one_seed_decides_nothing():
    d = paired_t(np.array([0.1]), np.array([0.2]))
    assert d.verdict == "undecided" and np.isnan(d.ci95[0])
