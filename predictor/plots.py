"""Figures of the accuracy report (drawn from a report dict, so they can be redrawn from report.json)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.definitions import FEATURE_NAMES
from safelane.core.figures import legend_outside, plain_log_ticks, save_figure
from safelane.core.figures import pyplot as _pyplot

TEST_DATA_SHARES = {"gap_m": "have a vehicle ahead in range", "min_gap_m": "have one within the next k steps",
                    "ttc_s": "close in on the vehicle ahead"}
"""What the share above each test-data histogram counts (the windows it draws)."""


def _save(fig, path: Path) -> Path:
    return save_figure(fig, path)


def _values(values) -> np.ndarray:
    """Floats with None (a NaN in report.json) as NaN."""
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def plot_error_vs_horizon(report: dict[str, Any], path: Path) -> Path:
    """Gap displacement error, dv RMSE and violation-at-step AUPRC per horizon step, one line per method."""
    plt = _pyplot()
    steps = np.arange(1, report["horizon"] + 1)
    panels = (("gap |dx| error [m]", lambda m: m["displacement"]["per_step"], "gap_displacement"),
              ("dv RMSE [m/s]", lambda m: m["groups"]["dv"]["rmse"], "dv_rmse"),
              ("violation at step j: AUPRC", lambda m: [s["auprc"] for s in m["rule"]["at_step"]],
               "violation_at_step_auprc"))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.9), layout="constrained")
    for ax, (label, get, key) in zip(axes, panels, strict=True):
        for c, (name, m) in enumerate(report["methods"].items()):
            ax.plot(steps, _values(get(m)), marker="o", color=f"C{c}", label=name)
            bands = m.get("ci95_per_step", {}).get(key)
            if bands:
                lo, hi = (_values(b) for b in zip(*bands, strict=True))
                ax.fill_between(steps, lo, hi, color=f"C{c}", alpha=0.12, linewidth=0)
        ax.set_xlabel("horizon step j")
        ax.set_ylabel(label)
        ax.set_xticks(steps)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), frameon=False, fontsize=8)
    fig.suptitle(f"Predictor vs baselines on {report.get('dataset', '?')} (bands: 95 % episode-bootstrap "
                 "intervals)")
    return _save(fig, path)


def plot_pr_curve(report: dict[str, Any], path: Path) -> Path:
    """Precision-recall curves of "violation within k" for every method, as steps, with the chance line.

    Average precision holds each threshold's precision over the recall it adds, so each curve is drawn
    as that step function (a straight line between thresholds would look better than the score is);
    the chance line is the share of windows that violate (a random score's precision).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    first = next(iter(report["methods"].values()))["rule"]["within_k"]
    prevalence = first["positives"] / first["n"] if first["n"] else float("nan")
    for name, m in report["methods"].items():
        curve = m["pr_curve_within_k"]
        auprc = m["rule"]["within_k"]["auprc"]
        if curve["recall"]:
            ax.step([0.0, *curve["recall"]], [curve["precision"][0], *curve["precision"]], where="pre",
                    label=f"{name} (AUPRC {auprc:.3f})")
    if not first["positives"]:
        ax.text(0.5, 0.5, f"undefined: no positive windows\n(none of the {first['n']:,} test windows "
                "violates the rule within k)", ha="center", va="center", transform=ax.transAxes)
        _unit_axes(ax, "recall", "precision", "Rule violation within k steps", None, top=1.02)
        return _save(fig, path)
    ax.axhline(prevalence, color="grey", linestyle=":", linewidth=1,
               label=f"chance (prevalence {prevalence:.3f})")
    _unit_axes(ax, "recall", "precision", "Rule violation within k steps", None, top=1.02)
    legend_outside(ax, ncol=2)
    return _save(fig, path)


def plot_feature_errors(report: dict[str, Any], path: Path) -> Path:
    """RMSE of every feature at the last horizon step per method: positions [m] and speeds [m/s] apart."""
    plt = _pyplot()
    methods = report["methods"]
    speeds = [i for i, name in enumerate(FEATURE_NAMES) if name.endswith(("_v", "_dv"))]
    units = (("position features [m]", [i for i in range(len(FEATURE_NAMES)) if i not in speeds]),
             ("speed features [m/s]", speeds))
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), gridspec_kw={"width_ratios": [2, 1]},
                             layout="constrained")
    width = 0.8 / len(methods)
    for ax, (unit, cols) in zip(axes, units, strict=True):
        x = np.arange(len(cols))
        for i, (name, m) in enumerate(methods.items()):
            values = _values(m["feature_rmse_last_step"][c] for c in cols)
            ax.bar(x + (i - (len(methods) - 1) / 2) * width, values, width, label=name)
        ax.set_xticks(x, [FEATURE_NAMES[c] for c in cols], rotation=60, ha="right")
        ax.set_ylabel(f"RMSE at step {report['horizon']}, {unit}")
        rmse = [m["feature_rmse_last_step"][c] for m in methods.values() for c in cols]
        positive = [v for v in rmse if v is not None and v > 0]
        if positive and max(positive) >= 10 * min(positive):  # a log axis only where values span decades
            ax.set_yscale("log")
            plain_log_ticks(ax.yaxis)
        ax.grid(alpha=0.3, axis="y")
    axes[1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, fontsize=8)
    return _save(fig, path)


def plot_trajectories(report: dict[str, Any], path: Path) -> Path:
    """Predicted vs true futures of the gap ahead for the report's sampled windows (``trajectories``)."""
    plt = _pyplot()
    t = report["trajectories"]
    h, k = len(t["history"][0]) if t["windows"] else 0, report["horizon"]
    past, future = np.arange(1 - h, 1) * report["dt_s"], np.arange(1, k + 1) * report["dt_s"]
    cols = 3
    rows = max(1, int(np.ceil(len(t["windows"]) / cols)))
    fig, axes = plt.subplots(rows, cols, figsize=(11, 2.8 * rows), squeeze=False)
    for i, (ax, w) in enumerate(zip(axes.ravel(), t["windows"], strict=False)):
        ax.plot(past, t["history"][i], color="black", marker=".", label="history")
        ax.plot(future, t["future"][i], color="black", linestyle="--", marker="o", label="true future")
        for c, (name, values) in enumerate(t["methods"].items()):
            ax.plot(future, values[i], marker="x", color=f"C{c}", label=name)
        ax.set_title(f"test window {w}", fontsize=8)
        ax.set_xlabel("time from now [s]")
        ax.set_ylabel(f"{t['feature']} [m]")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(t["windows"]):]:
        ax.set_axis_off()
    if t["windows"]:
        handles, labels = axes.ravel()[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper center", ncol=len(labels), frameon=False, fontsize=8,
                   bbox_to_anchor=(0.5, 0.0))
    fig.suptitle(f"Predicted vs true {t['feature']} (the gap to the vehicle ahead) for sampled windows")
    fig.tight_layout()
    return _save(fig, path)


def plot_test_data(report: dict[str, Any], path: Path) -> Path:
    """What the test windows hold (``test_data``): gaps, future minimum gaps, TTC ahead, actions."""
    from safelane.core.definitions import ACTION_NAMES

    plt = _pyplot()
    d = report["test_data"]
    panels = [("gap_m", "gap ahead (FC dx) now [m]", "C0"),
              ("min_gap_m", "least gap ahead, next k steps [m]", "C3"),
              ("ttc_s", "time to collision ahead [s]\n(> 30 s drawn at 30)", "C1")]
    panels = [p for p in panels if p[0] in d]
    fig, axes = plt.subplots(1, len(panels) + 1, figsize=(4.2 * (len(panels) + 1), 3.8), layout="constrained")
    for ax, (key, label, color) in zip(axes, panels, strict=False):
        hist = d[key]
        edges = np.asarray(hist["edges"])
        ax.stairs(hist["counts"], edges, fill=True, color=color)
        ax.set_xlabel(label)
        ax.set_ylabel("windows")
        ax.set_title(f"{hist['share']:.0%} of {d['windows']:,} windows {TEST_DATA_SHARES[key]}", fontsize=8)
    share = np.asarray(d["actions"], dtype=float) / max(sum(d["actions"]), 1)
    axes[-1].bar(np.arange(len(ACTION_NAMES)), share, color="C2")
    axes[-1].set_xticks(np.arange(len(ACTION_NAMES)), ACTION_NAMES, rotation=45, ha="right")
    axes[-1].set_ylabel("share of executed actions (history)")
    for ax in axes:
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("Test windows at their last history step")
    return _save(fig, path)


def plot_reliability(report: dict[str, Any], path: Path) -> Path:
    """Reliability diagram of ``P(violation within k)``: the risk head's and the oracle's, if present."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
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


def _unit_axes(ax, xlabel: str, ylabel: str, title: str, legend: str | None, top: float = 1.0) -> None:
    """Labels, a title, a legend (None: none here) and a grid on axes spanning [0, 1] x [0, top]."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, top)
    ax.set_title(title)
    if legend is not None:
        ax.legend(loc=legend, fontsize=8)
    ax.grid(alpha=0.3)
