"""Metric functions on worked numbers."""

import numpy as np
import pytest

from safelane.predictor.baselines import constant_velocity
from safelane.predictor.metrics import (
    average_precision,
    classification,
    displacement,
    evaluate_predictions,
    group_errors,
)
from safelane.rl.highway.config import HighwayConfig


def test_average_precision_worked_by_hand():
    # ranks: 1 (hit) p=1, 2 miss, 3 (hit) p=2/3 -> AP = (1 + 2/3) / 2
    assert average_precision(np.array([1, 0, 1, 0]), np.array([0.9, 0.8, 0.7, 0.1])) == pytest.approx(5 / 6)
    assert average_precision(np.array([1, 1]), np.array([0.2, 0.1])) == 1.0
    assert np.isnan(average_precision(np.array([0, 0]), np.array([1.0, 2.0])))


def test_average_precision_counts_tied_scores_as_one_threshold_like_sklearn():
    from sklearn.metrics import average_precision_score

    rng = np.random.default_rng(0)
    labels = rng.random(2000) < 0.1
    scores = np.round(rng.random(2000) + labels * 0.3, 1)     # 14 distinct values: many ties
    assert average_precision(labels, scores) == pytest.approx(average_precision_score(labels, scores), 1e-12)
    # persistence-like scores: half the windows tie at one value, so row order used to decide the metric
    tied = np.where(rng.random(2000) < 0.5, 0.0, scores)
    shuffled = rng.permutation(2000)
    assert average_precision(labels, tied) == average_precision(labels[shuffled], tied[shuffled])
    assert average_precision(labels, tied) == pytest.approx(average_precision_score(labels, tied), abs=1e-12)
    # infinite scores tie with each other too (no front vehicle: an infinite rule margin)
    infinite = np.where(rng.random(2000) < 0.3, -np.inf, scores)
    assert average_precision(labels, infinite) == pytest.approx(average_precision_score(
        labels, np.where(np.isinf(infinite), -1e9, infinite)), 1e-12)
    # all tied: one threshold, precision = base rate
    assert average_precision(labels, np.zeros(2000)) == pytest.approx(labels.mean())


def test_probability_scores_find_calibrated_and_miscalibrated_probabilities():
    from safelane.predictor.metrics import probability_scores

    rng = np.random.default_rng(0)
    p = rng.beta(0.5, 3.0, 200_000)                           # known probabilities, mostly small
    labels = rng.random(p.size) < p
    calibrated = probability_scores(labels, p)
    assert calibrated["ece"] < 0.005
    entropy = -np.mean(p * np.log(p + 1e-12) + (1 - p) * np.log(1 - p + 1e-12))
    assert calibrated["log_loss"] == pytest.approx(entropy, rel=0.02)
    overconfident = probability_scores(labels, np.sqrt(p))     # every probability pushed up
    assert overconfident["ece"] > 0.1 and overconfident["brier"] > calibrated["brier"]
    assert overconfident["auprc"] == pytest.approx(calibrated["auprc"])  # a monotone map ranks alike
    r = calibrated["reliability"]
    assert sum(r["count"]) == p.size and np.allclose(r["frequency"], r["mean_probability"], atol=0.02)


def test_classification_worked_by_hand():
    labels = np.array([True, True, False, False, True])
    margins = np.array([-1.0, 3.0, -2.0, 5.0, 0.0])          # predicted: T, F, T, F, T
    c = classification(labels, margins)
    assert c["precision"] == pytest.approx(2 / 3) and c["recall"] == pytest.approx(2 / 3)
    assert c["f1"] == pytest.approx(2 / 3)
    p = 1 / (1 + np.exp(margins / 2.0))
    assert c["brier"] == pytest.approx(np.mean((p - labels) ** 2))
    assert classification(labels, np.full(5, np.inf))["brier"] == pytest.approx(3 / 5)


def test_group_errors_and_displacement_respect_the_mask():
    pred, target = np.zeros((2, 2, 20)), np.zeros((2, 2, 20))
    target[:, :, 5] = [[1.0, 2.0], [3.0, 4.0]]                 # FC dx errors
    target[:, :, 2] = 99.0                                     # FL dx error, masked out below
    mask = np.ones((2, 2, 20), bool)
    mask[:, :, 2:5] = False
    d = displacement(pred, target, mask)
    # per step: mean |err| over the 5 comparable dx columns of 2 windows
    assert d["per_step"] == pytest.approx([(1 + 3) / 10, (2 + 4) / 10])
    assert d["fde"] == pytest.approx(0.6)
    assert d["miss_rate"] == pytest.approx(0.5)                 # |err| 2.0 is not above 2 m; 4.0 is
    g = group_errors(pred, target, mask)["dx"]
    assert g["mae"] == pytest.approx(d["per_step"])
    assert g["rmse"][0] == pytest.approx(np.sqrt((1 + 9) / 10))


def test_perfect_prediction_scores_perfectly():
    cfg = HighwayConfig()
    rng = np.random.default_rng(0)
    last = np.tile(np.r_[3.6, 27.0, [120.0, 5.0, 3.6] + [30.0, -3.0, 0.0] + [120.0, 5.0, -3.6]
                         + [-120.0, -5.0, 3.6, -120.0, -5.0, 0.0, -120.0, -5.0, -3.6]], (50, 1))
    last[:, 5] = rng.uniform(15, 60, 50)
    states = last[:, None, :]
    target = constant_velocity(states, 3, 1.0)
    m = evaluate_predictions(target, last, target, cfg)
    assert m["displacement"]["ade"] == 0.0 and m["displacement"]["miss_rate"] == 0.0
    within = m["rule"]["within_k"]
    assert within["positives"] > 0 and within["f1"] == 1.0 and within["auprc"] == 1.0


def test_threshold_for_precision_is_the_lowest_threshold_reaching_it():
    from safelane.predictor.metrics import threshold_for_precision

    rng = np.random.default_rng(3)
    labels = rng.random(400) < 0.2
    scores = np.round(np.where(labels, rng.random(400) * 0.6 + 0.3, rng.random(400) * 0.7), 2)  # ties
    for target in (0.5, 0.7, 0.9):
        got = threshold_for_precision(labels, scores, target)
        ok = [t for t in np.unique(scores) if labels[scores >= t].mean() >= target]
        assert got["threshold"] == (min(ok) if ok else None)
        if ok:
            flagged = scores >= got["threshold"]
            assert got["precision"] == labels[flagged].mean() and got["recall"] == labels[flagged].mean() \
                * flagged.sum() / labels.sum()
    assert threshold_for_precision(np.zeros(5, bool), np.arange(5.0), 0.5)["threshold"] is None
