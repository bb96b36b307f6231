"""Which predictor is better, decided by paired bootstrap intervals over episodes, never by point estimates.

Windows of one episode are strongly correlated (they overlap and share traffic), so the resampling
unit is the episode (a cluster bootstrap): each of :data:`N_BOOT` replicates draws the test episodes
with replacement and weights every window by its episode's count. All methods are scored on the
same replicate, so each comparison is paired. A method is named **best** at a metric only when the
95 % percentile interval of its difference to every other method excludes zero in its favour;
otherwise the verdict is a **tie** among the best point estimate and every method whose interval
with it holds zero. The intervals are those of the difference, so two methods can tie although
each one's own interval is narrow.

The statistics re-weighted per replicate are exactly the report's (per-step gap displacement error,
ADE, RMSE per feature group, average precision of "violation at step j" and "within k"); average
precision is recomputed from one sort per method, with the tied-score thresholds of
:func:`~safelane.predictor.metrics.ranked_counts`, so a replicate costs O(windows).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np

from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import static_margin

from .features import DX_COLUMNS, FEATURE_GROUPS
from .metrics import comparable_mask

N_BOOT: Final = 1000
"""Bootstrap replicates of every comparison."""
SEED: Final = 0
"""Seed of the replicates (the report is deterministic)."""
LEVEL: Final = 0.95
"""Coverage of the intervals."""


def replicate_weights(groups: np.ndarray, n_boot: int = N_BOOT, seed: int = SEED):
    """Yield, per replicate, each window's weight: how often its episode was drawn.

    Args:
        groups: the episode of each window ``(n,)`` (None-like: every window its own unit).
        n_boot: replicates.
        seed: random seed.
    """
    _, index = np.unique(np.asarray(groups), return_inverse=True)
    n_units = int(index.max()) + 1 if len(index) else 0
    rng = np.random.default_rng(seed)
    for _ in range(n_boot):
        counts = np.bincount(rng.integers(0, n_units, n_units), minlength=n_units)
        yield counts[index].astype(np.float64)


class _RankedLabels:
    """Labels in descending score order with tie-group ends: weighted average precision in O(n)."""

    def __init__(self, labels: np.ndarray, scores: np.ndarray) -> None:
        scores = np.asarray(scores, np.float64)
        scores = np.clip(np.where(np.isfinite(scores), scores, -1e6), -1e6, 1e6)
        self.order = np.argsort(-scores, kind="stable")
        ranked = scores[self.order]
        self.hits = np.asarray(labels, bool)[self.order]
        self.ends = np.r_[np.flatnonzero(ranked[1:] != ranked[:-1]), len(ranked) - 1]

    def average_precision(self, weights: np.ndarray) -> float:
        w = weights[self.order]
        tps = np.cumsum(w * self.hits)[self.ends]
        total = np.cumsum(w)[self.ends]
        positives = tps[-1] if len(tps) else 0.0
        if positives <= 0:
            return float("nan")
        with np.errstate(invalid="ignore", divide="ignore"):
            precision = np.where(total > 0, tps / total, 0.0)
        recall = tps / positives
        return float(np.sum(np.diff(recall, prepend=0.0) * precision))


@dataclass(frozen=True)
class _MethodSums:
    """Per-window sums of one method's errors (so a weighted mean is a dot product)."""

    dx_abs: np.ndarray      # (n, k) summed |dx error| over comparable slots
    dx_count: np.ndarray    # (n, k)
    sq: dict[str, tuple[np.ndarray, np.ndarray]]   # group -> ((n, k) squared error sum, count)
    at_step: list[_RankedLabels]
    within: _RankedLabels


def _sums(pred: np.ndarray, targets: np.ndarray, mask: np.ndarray, cfg: HighwayConfig,
          violations: np.ndarray) -> _MethodSums:
    err = np.asarray(pred, np.float64) - np.asarray(targets, np.float64)
    cols = list(DX_COLUMNS)
    m = mask[:, :, cols]
    dx_abs = np.where(m, np.abs(err[:, :, cols]), 0.0).sum(axis=2)
    sq = {}
    for group, gcols in FEATURE_GROUPS.items():
        gm = mask[:, :, list(gcols)]
        sq[group] = (np.where(gm, err[:, :, list(gcols)] ** 2, 0.0).sum(axis=2), gm.sum(axis=2).astype(float))
    margins = static_margin(np.asarray(pred, np.float64), cfg)
    at_step = [_RankedLabels(violations[:, j], -margins[:, j]) for j in range(targets.shape[1])]
    return _MethodSums(dx_abs, m.sum(axis=2).astype(float), sq, at_step,
                       _RankedLabels(violations.any(axis=1), -margins.min(axis=1)))


def _statistics(s: _MethodSums, w: np.ndarray) -> dict[str, np.ndarray]:
    """The report's statistics of one method under window weights ``w``: name -> ``(k,)`` or ``(1,)``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        per_step = (w @ s.dx_abs) / (w @ s.dx_count)
        out = {"gap_displacement": per_step, "ade": np.array([np.nanmean(per_step)]) if np.isfinite(
            per_step).any() else np.array([np.nan])}
        for group, (sq, count) in s.sq.items():
            out[f"{group}_rmse"] = np.sqrt((w @ sq) / (w @ count))
    out["violation_at_step_auprc"] = np.array([r.average_precision(w) for r in s.at_step])
    out["violation_within_k_auprc"] = np.array([s.within.average_precision(w)])
    return out


HIGHER_IS_BETTER: Final = {"violation_at_step_auprc", "violation_within_k_auprc"}
"""Statistics where a larger value is better (the others are errors)."""


def bootstrap_statistics(predictions: dict[str, np.ndarray], last_states: np.ndarray, targets: np.ndarray,
                         cfg: HighwayConfig, groups: np.ndarray | None, n_boot: int = N_BOOT,
                         seed: int = SEED) -> tuple[dict[str, dict[str, np.ndarray]],
                                                    dict[str, dict[str, np.ndarray]]]:
    """Every method's statistics on the data and on each episode-bootstrap replicate.

    Returns:
        ``(point, replicates)``: method -> statistic -> ``(m,)`` values on the data, and
        method -> statistic -> ``(n_boot, m)`` values on the replicates (all methods on the same draws).
    """
    mask = comparable_mask(last_states, targets, cfg.sensing_range_m)
    violations = static_margin(np.asarray(targets, np.float64), cfg) <= 0
    sums = {name: _sums(pred, targets, mask, cfg, violations) for name, pred in predictions.items()}
    ones = np.ones(len(targets))
    point = {name: _statistics(s, ones) for name, s in sums.items()}
    groups = np.arange(len(targets)) if groups is None else np.asarray(groups)
    draws: dict[str, dict[str, list]] = {name: {k: [] for k in point[name]} for name in sums}
    for w in replicate_weights(groups, n_boot, seed):
        for name, s in sums.items():
            for key, value in _statistics(s, w).items():
                draws[name][key].append(value)
    replicates = {name: {k: np.asarray(v) for k, v in d.items()} for name, d in draws.items()}
    return point, replicates


def interval(samples: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    """Percentile interval of bootstrap samples (NaN replicates left out; NaN if none is finite)."""
    finite = samples[np.isfinite(samples)]
    if not len(finite):
        return float("nan"), float("nan")
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(finite, [tail, 100 - tail])
    return float(lo), float(hi)


def verdict(names: list[str], point: np.ndarray, draws: np.ndarray, higher: bool) -> dict:
    """The best method at one statistic, or a tie, from paired intervals of the differences.

    Args:
        names: the methods.
        point: their values on the data ``(m,)``.
        draws: their values on the same replicates ``(n_boot, m)``.
        higher: larger is better.

    Returns:
        ``{"winner": name or None, "tied": [names not separable from the best], "label": "model" or
        "tie: model, idm", "intervals": {other: [lo, hi] of best − other, signed so > 0 favours best}}``.
    """
    sign = 1.0 if higher else -1.0
    clean = np.where(np.isfinite(point), sign * point, -np.inf)
    if not np.isfinite(clean).any():
        return {"winner": None, "tied": [], "label": UNDEFINED_AUPRC if higher else "-", "intervals": {}}
    best = int(np.argmax(clean))
    tied, intervals = [names[best]], {}
    for j, name in enumerate(names):
        if j == best:
            continue
        lo, hi = interval(sign * (draws[:, best] - draws[:, j]))
        intervals[name] = [lo, hi]
        if not (lo > 0) and np.isfinite(point[j]):
            tied.append(name)
    winner = names[best] if len(tied) == 1 else None
    return {"winner": winner, "tied": tied, "label": winner or "tie: " + ", ".join(tied),
            "intervals": intervals}


def compare(a: str, b: str, point: dict, draws: dict, key: str, step: int) -> dict:
    """Method ``a`` against ``b`` at one statistic: difference, its interval and "better/worse/tie"."""
    higher = key in HIGHER_IS_BETTER
    diff = float(point[a][key][step] - point[b][key][step])
    lo, hi = interval(draws[a][key][:, step] - draws[b][key][:, step])
    if not np.isfinite(diff):
        return {"difference": diff, "ci95": [lo, hi], "verdict": undefined(key)}
    good, bad = (lo > 0, hi < 0) if higher else (hi < 0, lo > 0)
    word = "better" if good else "worse" if bad else "tie"
    return {"difference": diff, "ci95": [lo, hi], "verdict": word}


def undefined(key: str) -> str:
    """The verdict of a statistic that is not defined on these windows."""
    return UNDEFINED_AUPRC if key in HIGHER_IS_BETTER else "undefined (no comparable windows)"


UNDEFINED_AUPRC: Final = "undefined (no positive windows)"
"""The verdict of an AUPRC on windows none of which violates the rule."""


def all_verdicts(names: list[str], point: dict, draws: dict,
                 keys: Callable[[str], bool] = lambda key: key != "ade") -> dict[str, list[dict]]:
    """:func:`verdict` of every statistic at every step: statistic -> one verdict per step."""
    out = {}
    for key in point[names[0]]:
        if not keys(key):
            continue
        steps = len(point[names[0]][key])
        out[key] = [verdict(names, np.array([point[n][key][j] for n in names]),
                            np.stack([draws[n][key][:, j] for n in names], axis=1), key in HIGHER_IS_BETTER)
                    for j in range(steps)]
    return out
