"""Figures of the accuracy report (drawn from a report dict, so they can be redrawn from report.json)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.definitions import FEATURE_NAMES


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_error_vs_horizon(report: dict[str, Any], path: Path) -> Path:
    """Gap displacement error, dv RMSE and violation-at-step AUPRC per horizon step, one line per method."""
    plt = _pyplot()
    steps = np.arange(1, report["horizon"] + 1)
    panels = (("gap |dx| error [m]", lambda m: m["displacement"]["per_step"]),
              ("dv RMSE [m/s]", lambda m: m["groups"]["dv"]["rmse"]),
              ("violation at step j: AUPRC", lambda m: [s["auprc"] for s in m["rule"]["at_step"]]))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), dpi=110)
    for ax, (label, get) in zip(axes, panels, strict=True):
        for name, m in report["methods"].items():
            ax.plot(steps, [np.nan if v is None else v for v in get(m)], marker="o", label=name)
        ax.set_xlabel("horizon step j")
        ax.set_ylabel(label)
        ax.set_xticks(steps)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"Predictor vs baselines on {report.get('dataset', '?')}")
    return _save(fig, path)


def plot_pr_curve(report: dict[str, Any], path: Path) -> Path:
    """Precision-recall curve of "violation within k" for every method."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 4.2), dpi=110)
    for name, m in report["methods"].items():
        curve = m["pr_curve_within_k"]
        auprc = m["rule"]["within_k"]["auprc"]
        ax.plot(curve["recall"], curve["precision"], label=f"{name} (AUPRC {auprc:.3f})")
    _unit_axes(ax, "recall", "precision", "Rule violation within k steps", "lower left", top=1.02)
    return _save(fig, path)


def plot_feature_errors(report: dict[str, Any], path: Path) -> Path:
    """RMSE of every feature at the last horizon step, grouped bars per method."""
    plt = _pyplot()
    methods = report["methods"]
    x = np.arange(len(FEATURE_NAMES))
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(12, 3.8), dpi=110)
    for i, (name, m) in enumerate(methods.items()):
        values = [np.nan if v is None else v for v in m["feature_rmse_last_step"]]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, values, width, label=name)
    ax.set_xticks(x, FEATURE_NAMES, rotation=60, ha="right")
    ax.set_ylabel(f"RMSE at step {report['horizon']} (m, m/s)")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def plot_reliability(report: dict[str, Any], path: Path) -> Path:
    """Reliability diagram of ``P(violation within k)``: the risk head's and the oracle's, if present."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.6, 4.2), dpi=110)
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="perfectly calibrated")
    for key, label in (("risk_head", "risk head"), ("oracle", "oracle")):
        if key not in report:
            continue
        scores = report[key]["within_k"]
        bins = scores["reliability"]
        if key == "oracle":
            label = f"oracle, N={report['oracle']['samples']}"
        ax.plot(bins["mean_probability"], bins["frequency"], marker="o",
                label=f"{label} (ECE {scores['ece']:.4f})")
    _unit_axes(ax, "predicted P(violation within k)", "observed frequency",
               "Reliability of violation probabilities", "upper left")
    return _save(fig, path)


def _unit_axes(ax, xlabel: str, ylabel: str, title: str, legend: str, top: float = 1.0) -> None:
    """Labels, a title, a legend and a grid on axes spanning [0, 1] x [0, top]."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, top)
    ax.set_title(title)
    ax.legend(loc=legend)
    ax.grid(alpha=0.3)
