"""Horizon metrics of a k-step predictor, in physical units, for the model and the baselines alike.

Per horizon step j = 1..k: RMSE and MAE per feature group (ego_y, ego_v, dx, dv, dy); the gap
features' displacement error (ADE over all steps, FDE at step k) and the miss rate; and, for the
safety rule, "violation at step j" and "violation within k" scored by the minimum predicted rule
margin: precision, recall and F1 at margin <= 0, AUPRC (average precision), and the Brier score of
``p = sigmoid(-margin / BRIER_SCALE_M)``. A slot's features count only where the slot is occupied both
in the last history state and in the target (a vehicle entering or leaving the sensing range is not
a dynamics error).
"""

from __future__ import annotations

from typing import Final

import numpy as np

from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import static_margin

from .features import DX_COLUMNS, FEATURE_GROUPS, feature_mask

MISS_THRESHOLD_M: Final = 2.0
"""A window misses when some occupied slot's dx is off by more than this at step k [m]."""
BRIER_SCALE_M: Final = 2.0
"""Margin scale of the probability used by the Brier score [m]."""


def comparable_mask(last_states: np.ndarray, targets: np.ndarray, sensing_range_m: float) -> np.ndarray:
    """``(n, k, 20)`` features that are real both at time t and at t + j."""
    now = feature_mask(last_states, sensing_range_m)[:, None, :]
    return now & feature_mask(targets, sensing_range_m)


def group_errors(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict[str, dict[str, list]]:
    """RMSE and MAE per feature group and horizon step (``nan`` where nothing is comparable).

    >>> p = np.zeros((2, 1, 20)); t = np.zeros((2, 1, 20)); t[:, 0, 1] = [1.0, 3.0]
    >>> e = group_errors(p, t, np.ones((2, 1, 20), bool))["ego_v"]
    >>> [round(e["rmse"][0], 4), e["mae"][0]]
    [2.2361, 2.0]
    """
    err = np.asarray(pred, np.float64) - np.asarray(target, np.float64)
    out = {}
    for group, cols in FEATURE_GROUPS.items():
        e, m = err[:, :, list(cols)], mask[:, :, list(cols)]
        count = m.sum(axis=(0, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            rmse = np.sqrt(np.where(m, e * e, 0).sum(axis=(0, 2)) / count)
            mae = np.where(m, np.abs(e), 0).sum(axis=(0, 2)) / count
        out[group] = {"rmse": rmse.tolist(), "mae": mae.tolist()}
    return out


def displacement(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict[str, object]:
    """Per-step mean |dx error| over comparable slots, ADE, FDE and the miss rate at step k."""
    cols = list(DX_COLUMNS)
    err = np.abs(np.asarray(pred, np.float64)[:, :, cols] - np.asarray(target, np.float64)[:, :, cols])
    m = mask[:, :, cols]
    with np.errstate(invalid="ignore", divide="ignore"):
        per_step = np.where(m, err, 0).sum(axis=(0, 2)) / m.sum(axis=(0, 2))
    worst_final = np.where(m[:, -1], err[:, -1], 0).max(axis=1)
    return {"per_step": per_step.tolist(), "ade": float(np.nanmean(per_step)), "fde": float(per_step[-1]),
            "miss_rate": float(np.mean(worst_final > MISS_THRESHOLD_M))}


def ranked_counts(labels: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True and false positives at each distinct score threshold, highest score first.

    Tied scores form one threshold (they are flagged together), so the result does not depend on the
    order of the rows.
    """
    order, ends = _tie_groups(scores)
    tps = np.cumsum(np.asarray(labels, bool)[order])[ends]
    return tps, ends + 1 - tps


def _tie_groups(scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The order of ``scores``, highest first, and the position of the last item of each tie group in it."""
    scores = np.asarray(scores, np.float64)
    order = np.argsort(-scores, kind="stable")
    ranked = scores[order]
    return order, np.r_[np.flatnonzero(ranked[1:] != ranked[:-1]), len(ranked) - 1]


def average_precision(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the precision-recall curve as average precision, one threshold per distinct score.

    The step-wise sum ``sum_n (R_n - R_{n-1}) P_n`` of scikit-learn's ``average_precision_score``
    (tested equal to it, ties included).

    >>> average_precision(np.array([1, 0, 1, 0]), np.array([0.9, 0.8, 0.7, 0.1]))
    0.8333333333333333
    """
    labels = np.asarray(labels, bool)
    if not labels.any():
        return float("nan")
    tps, fps = ranked_counts(labels, scores)
    precision = tps / (tps + fps)
    recall = tps / labels.sum()
    return float(np.sum(np.diff(recall, prepend=0.0) * precision))


def soft_average_precision(probabilities: np.ndarray, scores: np.ndarray) -> float:
    """Average precision against probabilistic labels.

    Each item is a positive of weight ``p`` and a negative of weight ``1 - p`` (the expected counts of
    a label drawn with probability ``p``).

    With labels of 0 and 1 it is :func:`average_precision`:

    >>> soft_average_precision(np.array([1.0, 0.0, 1.0, 0.0]), np.array([0.9, 0.8, 0.7, 0.1]))
    0.8333333333333333
    >>> soft_average_precision(np.array([0.5, 0.5]), np.array([0.9, 0.1]))
    0.5
    """
    p = np.asarray(probabilities, np.float64)
    if not p.sum() > 0:
        return float("nan")
    order, ends = _tie_groups(scores)
    tps = np.cumsum(p[order])[ends]   # expected true positives at each threshold
    precision = tps / (ends + 1)
    recall = tps / p.sum()
    return float(np.sum(np.diff(recall, prepend=0.0) * precision))


def recall_at_precision(labels: np.ndarray, scores: np.ndarray, precision: float = 0.8) -> float:
    """Largest recall over the thresholds whose precision is at least ``precision`` (0 if none).

    >>> recall_at_precision(np.array([1, 1, 0, 1]), np.array([0.9, 0.8, 0.7, 0.1]))
    0.6666666666666666
    """
    labels = np.asarray(labels, bool)
    if not labels.any():
        return float("nan")
    tps, fps = ranked_counts(labels, np.asarray(scores, np.float64))
    ok = tps / (tps + fps) >= precision
    return float(tps[ok].max() / labels.sum()) if ok.any() else 0.0


def threshold_for_precision(labels: np.ndarray, scores: np.ndarray, precision: float) -> dict[str, object]:
    """The lowest score threshold whose flags (``score >= threshold``) have at least ``precision``.

    The lowest such threshold has the largest recall among them. Returns the threshold (None when no
    threshold reaches the precision, or there are no positives) with the precision and recall it
    gives on these windows, and their counts.

    >>> t = threshold_for_precision(np.array([1, 1, 0, 1]), np.array([0.9, 0.8, 0.7, 0.1]), 0.8)
    >>> t["threshold"], round(t["recall"], 3)
    (0.8, 0.667)
    """
    labels, scores = np.asarray(labels, bool), np.asarray(scores, np.float64)
    out: dict[str, object] = {"precision_target": float(precision), "threshold": None, "precision": None,
                              "recall": None, "windows": int(len(labels)), "positives": int(labels.sum())}
    if not labels.any():
        return out
    tps, fps = ranked_counts(labels, scores)
    ok = np.flatnonzero(tps / (tps + fps) >= precision)
    if len(ok) == 0:
        return out
    i = ok[-1]                                   # the last qualifying group: lowest score, most recall
    ranked = np.sort(scores)[::-1]
    out.update(threshold=float(ranked[tps[i] + fps[i] - 1]), precision=float(tps[i] / (tps[i] + fps[i])),
               recall=float(tps[i] / labels.sum()))
    return out


ECE_BINS = 15
"""Equal-width probability bins of the expected calibration error and the reliability diagram."""


def probability_scores(labels: np.ndarray, probs: np.ndarray, bins: int = ECE_BINS) -> dict[str, object]:
    """AUPRC, Brier, log-loss, expected calibration error and reliability bins of probabilities.

    ECE is the count-weighted mean |observed frequency - mean probability| over equal-width bins
    (Guo et al. 2017); the reliability rows give, per non-empty bin, the mean probability, the observed
    frequency and the count.
    """
    labels = np.asarray(labels, bool)
    p = np.clip(np.asarray(probs, np.float64), 0.0, 1.0)
    eps = 1e-12
    which = np.minimum((p * bins).astype(int), bins - 1)
    count = np.bincount(which, minlength=bins)
    mean_p = np.bincount(which, p, minlength=bins)
    freq = np.bincount(which, labels.astype(np.float64), minlength=bins)
    filled = count > 0
    mean_p, freq = mean_p[filled] / count[filled], freq[filled] / count[filled]
    return {"auprc": average_precision(labels, p), "recall_at_p80": recall_at_precision(labels, p),
            "brier": float(np.mean((p - labels) ** 2)),
            "log_loss": float(-np.mean(np.where(labels, np.log(p + eps), np.log(1 - p + eps)))),
            "ece": float(np.sum(count[filled] * np.abs(freq - mean_p)) / len(p)),
            "reliability": {"mean_probability": mean_p.tolist(), "frequency": freq.tolist(),
                            "count": count[filled].tolist()},
            "positives": int(labels.sum()), "n": int(len(labels))}


def classification(labels: np.ndarray, margins: np.ndarray) -> dict[str, float]:
    """Precision, recall, F1 (violation = margin <= 0), AUPRC and Brier score of one binary task."""
    labels = np.asarray(labels, bool)
    margins = np.asarray(margins, np.float64)
    predicted = margins <= 0
    tp = float(np.sum(predicted & labels))
    precision = tp / predicted.sum() if predicted.any() else float("nan")
    recall = tp / labels.sum() if labels.any() else float("nan")
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    finite = np.clip(np.where(np.isfinite(margins), margins, 1e6), -1e6, 1e6)
    prob = 1.0 / (1.0 + np.exp(np.clip(finite / BRIER_SCALE_M, -50, 50)))
    return {"precision": precision, "recall": recall, "f1": f1,
            "auprc": average_precision(labels, -finite),
            "recall_at_p80": recall_at_precision(labels, -finite),
            "brier": float(np.mean((prob - labels) ** 2)), "positives": int(labels.sum()),
            "n": int(len(labels))}


def rule_metrics(pred: np.ndarray, target: np.ndarray, cfg: HighwayConfig) -> dict[str, object]:
    """"Violation at step j" (each j) and "violation within k" scored by predicted rule margins."""
    true_violation = static_margin(target, cfg) <= 0                       # (n, k)
    margins = static_margin(pred, cfg)                                      # (n, k)
    at_step = [classification(true_violation[:, j], margins[:, j]) for j in range(target.shape[1])]
    within = classification(true_violation.any(axis=1), margins.min(axis=1))
    return {"at_step": at_step, "within_k": within}


def evaluate_predictions(pred: np.ndarray, last_states: np.ndarray, target: np.ndarray,
                         cfg: HighwayConfig) -> dict[str, object]:
    """All metrics of one predictor on one set of windows."""
    mask = comparable_mask(last_states, target, cfg.sensing_range_m)
    return {"groups": group_errors(pred, target, mask), "displacement": displacement(pred, target, mask),
            "rule": rule_metrics(pred, target, cfg)}
