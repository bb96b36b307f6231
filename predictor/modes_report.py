"""Multi-modal trajectory metrics, as Argoverse and Waymo report them, on the gap features.

A window's displacement error of one trajectory is the mean ``|dx error|`` over its comparable slots
and steps (ADE) or over the comparable slots of step k (FDE). Over K trajectories with probabilities:

- ``min_ade_m`` / ``min_fde_m``: the best trajectory's ADE / FDE per window, averaged over windows;
- ``brier_min_fde_m``: minFDE plus ``(1 - p)^2`` of the trajectory that attains it (Argoverse 2);
- ``miss_rate``: share of windows where every trajectory misses some comparable slot at step k by more
  than :data:`~safelane.predictor.metrics.MISS_THRESHOLD_M`;
- ``nll_per_step``: the mixture's negative log-likelihood of each comparable slot's true ``dx`` at
  step j, ``-log sum_m p_m Laplace(dx | mu_m, b_m)``, averaged over windows and slots [nats].

With K = 1 (any point predictor, probability 1) the same definitions give the point prediction's
per-window ADE and FDE, which is how the report compares K trajectories with the single-mode model.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.special import logsumexp

from safelane.rl.highway.config import HighwayConfig

from .features import DX_COLUMNS
from .metrics import MISS_THRESHOLD_M, comparable_mask


def mode_metrics(trajectories: np.ndarray, probs: np.ndarray, last_states: np.ndarray, targets: np.ndarray,
                 cfg: HighwayConfig, scales_m: np.ndarray | None = None) -> dict[str, Any]:
    """The module docstring's metrics for ``(n, K, k, 20)`` trajectories and ``(n, K)`` probabilities.

    ``scales_m`` ``(n, K, k, 6)``: the Laplace scales of the gap features [m]; the NLL needs them.

    >>> t = np.zeros((1, 2, 1, 20)); t[0, 1, 0, 2] = 3.0
    >>> y = np.zeros((1, 1, 20)); y[0, 0, 2] = 3.0
    >>> last = np.full((1, 20), 200.0); last[0, 2] = 0.0
    >>> m = mode_metrics(t, np.array([[0.75, 0.25]]), last, y, HighwayConfig())
    >>> m["min_fde_m"], m["brier_min_fde_m"], m["miss_rate"]
    (0.0, 0.5625, 0.0)
    """
    cols = list(DX_COLUMNS)
    mask = comparable_mask(last_states, targets, cfg.sensing_range_m)[:, :, cols]          # (n, k, 6)
    err = np.abs(np.asarray(trajectories, np.float64)[..., cols]
                 - np.asarray(targets, np.float64)[:, None, :, cols])                      # (n, K, k, 6)
    counted = np.where(mask[:, None], err, 0.0)
    n_all, n_final = mask.sum(axis=(1, 2)), mask[:, -1].sum(axis=1)
    has, has_final = n_all > 0, n_final > 0
    ade = counted.sum(axis=(2, 3))[has] / n_all[has, None]                                 # (n', K)
    fde = counted[:, :, -1].sum(axis=2)[has_final] / n_final[has_final, None]
    best = fde.argmin(axis=1)
    p_best = np.asarray(probs, np.float64)[has_final][np.arange(len(best)), best]
    worst_final = counted[:, :, -1].max(axis=2).min(axis=1)
    out = {"modes": int(trajectories.shape[1]), "windows": int(len(targets)),
           "min_ade_m": _mean(ade.min(axis=1)), "min_fde_m": _mean(fde.min(axis=1)),
           "brier_min_fde_m": _mean(fde.min(axis=1) + (1.0 - p_best) ** 2),
           "miss_rate": float(np.mean(worst_final > MISS_THRESHOLD_M)) if len(targets) else float("nan")}
    if scales_m is not None:
        out["nll_per_step"] = nll_per_step(err, probs, scales_m, mask)
    return out


def nll_per_step(err: np.ndarray, probs: np.ndarray, scales_m: np.ndarray, mask: np.ndarray) -> list[float]:
    """Mixture NLL of the true gap features per horizon step (see the module docstring) [nats]."""
    b = np.maximum(np.asarray(scales_m, np.float64), 1e-6)
    log_pdf = -np.log(2.0 * b) - err / b                                                   # (n, K, k, 6)
    with np.errstate(divide="ignore"):
        log_p = np.log(np.asarray(probs, np.float64))[:, :, None, None]
    mix = logsumexp(log_p + log_pdf, axis=1)                                                # (n, k, 6)
    count = mask.sum(axis=(0, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (-np.where(mask, mix, 0.0).sum(axis=(0, 2)) / count).tolist()


def modes_markdown(section: dict[str, Any], top1: dict[str, Any], fmt) -> list[str]:
    """The report's K-trajectory table: the K trajectories beside the most probable one alone."""
    k = section["modes"]
    nll = " / ".join(fmt(v) for v in section.get("nll_per_step", []))
    return [f"## K = {k} trajectories", "",
            f"| trajectories | minADE@K [m] | minFDE@K [m] | brier-minFDE [m] | miss rate at "
            f"{MISS_THRESHOLD_M:g} m | NLL per step [nats] |", "|---|---|---|---|---|---|",
            f"| all {k} | {fmt(section['min_ade_m'])} | {fmt(section['min_fde_m'])} | "
            f"{fmt(section['brier_min_fde_m'])} | {fmt(section['miss_rate'])} | {nll} |",
            f"| most probable | {fmt(top1['min_ade_m'])} | {fmt(top1['min_fde_m'])} | "
            f"{fmt(top1['brier_min_fde_m'])} | {fmt(top1['miss_rate'])} | |", "",
            "Per-window errors over the comparable slots (Argoverse's definitions on the gap features); "
            "the NLL is the mixture's, per comparable slot.", ""]


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else float("nan")
