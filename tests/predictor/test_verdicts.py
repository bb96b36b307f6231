"""Verdicts from paired episode-bootstrap intervals: ties on equal methods, winners on clear gaps."""

import numpy as np
import pytest

from safelane.predictor.metrics import average_precision
from safelane.predictor.verdicts import _RankedLabels, compare, interval, replicate_weights, verdict


def test_weighted_average_precision_with_unit_weights_is_the_report_s_and_handles_ties():
    rng = np.random.default_rng(1)
    labels = rng.random(300) < 0.1
    scores = np.round(rng.normal(size=300) + labels, 1)             # many tied scores
    ranked = _RankedLabels(labels, scores)
    assert ranked.average_precision(np.ones(300)) == pytest.approx(average_precision(labels, scores))
    w = rng.integers(0, 3, 300).astype(float)                        # weights = duplicated rows
    rows = np.repeat(np.arange(300), w.astype(int))
    assert ranked.average_precision(w) == pytest.approx(average_precision(labels[rows], scores[rows]))


def test_replicates_draw_whole_episodes():
    groups = np.repeat([10, 20, 30], [2, 3, 5])
    for w in replicate_weights(groups, n_boot=20, seed=3):
        assert w.sum() == pytest.approx(
            sum(n * c for n, c in zip([2, 3, 5], [w[0], w[2], w[5]], strict=True)))   # one count per episode
        assert len(set(w[:2])) == len(set(w[2:5])) == len(set(w[5:])) == 1


def draws_of(values_a, values_b, groups, n_boot=500):
    """Bootstrap means of two paired per-window values (the shape verdict() takes)."""
    out = []
    for w in replicate_weights(groups, n_boot, seed=0):
        out.append([w @ values_a / w.sum(), w @ values_b / w.sum()])
    return np.array(out)


def test_equal_methods_tie_and_a_clear_gap_wins():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(40), 10)
    a = rng.normal(1.0, 0.3, 400)
    same = verdict(["a", "b"], np.array([a.mean(), a.mean()]), draws_of(a, a.copy(), groups), higher=False)
    assert same["winner"] is None and same["label"] == "tie: a, b"
    b = a + 0.5                                                       # b's error is 0.5 larger everywhere
    clear = verdict(["a", "b"], np.array([a.mean(), b.mean()]), draws_of(a, b, groups), higher=False)
    assert clear["winner"] == "a" and clear["intervals"]["b"][0] > 0
    higher = verdict(["a", "b"], np.array([a.mean(), b.mean()]), draws_of(a, b, groups), higher=True)
    assert higher["winner"] == "b"


def test_a_hair_of_difference_on_noisy_data_is_a_tie_not_a_winner():
    rng = np.random.default_rng(2)
    groups = np.repeat(np.arange(30), 20)
    a = rng.normal(1.0, 1.0, 600)
    b = a + rng.normal(0.002, 0.5, 600)
    v = verdict(["a", "b"], np.array([a.mean(), b.mean()]), draws_of(a, b, groups), higher=False)
    assert v["winner"] is None and set(v["tied"]) == {"a", "b"}


def test_episode_units_widen_the_interval_of_correlated_windows():
    rng = np.random.default_rng(4)
    episode_effect = np.repeat(rng.normal(0, 1, 20), 50)              # windows of an episode move together
    diff = 0.1 + episode_effect + rng.normal(0, 0.1, 1000)
    by_episode = draws_of(diff, np.zeros(1000), np.repeat(np.arange(20), 50))
    by_window = draws_of(diff, np.zeros(1000), np.arange(1000))
    width = [np.subtract(*interval(d[:, 0] - d[:, 1])[::-1]) for d in (by_episode, by_window)]
    assert width[0] > 3 * width[1]


def test_compare_words_follow_the_interval():
    point = {"m": {"e": np.array([1.0])}, "c": {"e": np.array([2.0])}}
    lower = {"m": {"e": np.full((100, 1), 1.0) + np.linspace(-0.1, 0.1, 100)[:, None]},
             "c": {"e": np.full((100, 1), 2.0)}}
    assert compare("m", "c", point, lower, "e", 0)["verdict"] == "better"      # an error: lower is better
    overlap = {"m": {"e": np.linspace(0.0, 2.0, 100)[:, None]}, "c": {"e": np.full((100, 1), 1.0)}}
    assert compare("m", "c", point, overlap, "e", 0)["verdict"] == "tie"
    assert compare("c", "m", point, lower, "e", 0)["verdict"] == "worse"
