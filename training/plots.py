"""Figures in the style of the seed paper: learning curves (Fig. 4) and collisions per density (Fig. 5)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curve(evals: list[dict], path: Path, title: str = "Greedy evaluation during training",
                   ylabel: str = "average cumulative reward (greedy)") -> None:
    """Average cumulative reward of the greedy policy vs training episode, one line per variant.

    ``evals`` rows need ``variant``, ``seed``, ``episode`` and ``mean_return``; with several seeds the
    line is their mean and the band their min-max.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    by_variant: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in evals:
        by_variant[row["variant"]][int(row["episode"])].append(float(row["mean_return"]))
    for variant, points in sorted(by_variant.items()):
        episodes = np.array(sorted(points))
        values = [points[e] for e in episodes]
        mean = np.array([np.mean(v) for v in values])
        ax.plot(episodes, mean, marker="o", markersize=3, label=variant)
        if max(len(v) for v in values) > 1:
            ax.fill_between(episodes, [min(v) for v in values], [max(v) for v in values], alpha=0.2)
    ax.set_xlabel("training episode")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def seed_curves(series: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str, ylabel: str,
                band_label: str = "band: 95 % seed-bootstrap interval of the mean") -> None:
    """Learning curves: every seed faintly, their mean, and a labelled interval band per variant.

    ``series`` maps a variant to ``(episodes, values)`` with ``values`` ``(seeds, points)``; the band is
    the seed-bootstrap interval of the mean (:func:`safelane.training.seed_stats.mean_interval`).
    """
    from .seed_stats import mean_interval

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for k, (variant, (episodes, values)) in enumerate(series.items()):
        color = f"C{k}"
        for seed_curve in values:
            ax.plot(episodes, seed_curve, color=color, alpha=0.18, linewidth=0.7)
        ax.plot(episodes, values.mean(axis=0), color=color, linewidth=1.8,
                label=f"{variant}: mean of {len(values)} seeds (thin: each seed)")
        if len(values) > 1:
            lo, hi = mean_interval(values)
            ax.fill_between(episodes, lo, hi, color=color, alpha=0.25, linewidth=0,
                            label=band_label if k == 0 else None)
    ax.set_xlabel("training episode")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def collision_bars(rows: list[dict], path: Path, title: str = "Collisions per traffic density",
                   ylabel: str = "collision rate (95 % Wilson interval)") -> None:
    """Grouped bars of collision rate per density and policy, with 95 % intervals.

    ``rows`` need ``policy``, ``traffic``, ``collision_rate`` and ``collision_ci95`` (lo, hi; ``None``
    draws no error bar); ``ylabel`` says what the interval is.
    """
    plt = _pyplot()
    policies = sorted({r["policy"] for r in rows})
    densities = sorted({int(r["traffic"]) for r in rows})
    width = 0.8 / max(len(policies), 1)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    x = np.arange(len(densities))
    for k, policy in enumerate(policies):
        sel = {int(r["traffic"]): r for r in rows if r["policy"] == policy}
        rate = np.array([sel[d]["collision_rate"] if d in sel else np.nan for d in densities])
        ci = [sel[d]["collision_ci95"] if d in sel and sel[d]["collision_ci95"] else (np.nan, np.nan)
              for d in densities]
        lo, hi = np.array([c[0] for c in ci]), np.array([c[1] for c in ci])
        err = None if np.isnan(lo).all() else np.clip(np.vstack([rate - lo, hi - rate]), 0.0, None)
        ax.bar(x + (k - (len(policies) - 1) / 2) * width, rate, width, label=policy, yerr=err, capsize=3)
    ax.set_xticks(x, [str(d) for d in densities])
    ax.set_xlabel("traffic vehicles")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def constraint_curves(metrics: list[dict], limit: float, path: Path, block: int = 100) -> None:
    """A constrained run's training: return, cost against the limit and the multiplier.

    Block means per seed (thin) and their mean.

    ``metrics`` are ``metrics.csv`` rows (``seed``, ``episode``, ``total_reward``, ``cost``,
    ``lagrange_multiplier``).
    """
    plt = _pyplot()
    by_seed: dict[int, list[dict]] = defaultdict(list)
    for row in metrics:
        by_seed[int(row["seed"])].append(row)
    n = min(len(rows) for rows in by_seed.values())
    block = max(1, min(block, n // 10))  # at least ten points on a short run
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 3.6), dpi=150)
    panels = (("total_reward", "episodic return"), ("cost", "episodic cost"),
              ("lagrange_multiplier", "Lagrange multiplier (episode end)"))
    for ax, (key, label) in zip(axes, panels, strict=True):
        curves = []
        for rows in by_seed.values():
            rows = sorted(rows, key=lambda r: int(r["episode"]))[: n - n % block]
            values = np.array([float(r[key]) for r in rows]).reshape(-1, block).mean(axis=1)
            curves.append(values)
            ends = np.arange(1, len(values) + 1) * block
            ax.plot(ends, values, color="C0", alpha=0.2, linewidth=0.7)
        ax.plot(ends, np.mean(curves, axis=0), color="C0", linewidth=1.8, marker="o", markersize=2,
                label=f"mean of {len(curves)} seed(s) (thin: each)")
        if key == "cost":
            ax.axhline(limit, color="C3", linestyle="--", label=f"cost limit {limit:g}")
        ax.set_xlabel("training episode")
        ax.set_ylabel(label)
        ax.set_title(f"mean per {block} episodes", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
