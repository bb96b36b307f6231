"""Figures in the style of the seed paper: learning curves (Fig. 4) and collisions per density (Fig. 5)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from safelane.core.figures import integer_ticks, legend_outside, plain_log_ticks, save_figure
from safelane.core.figures import pyplot as _pyplot

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.training.runtime.records import EvaluationRow


def learning_curve(evals: list[dict], path: Path, title: str = "Greedy evaluation during training",
                   ylabel: str = "average cumulative reward (greedy)") -> None:
    """Average cumulative reward of the greedy policy vs training episode, one line per variant.

    ``evals`` rows need ``variant``, ``seed``, ``episode`` and ``mean_return``; with several seeds the
    line is their mean and the (labelled) band its 95 % interval over seeds
    (:func:`~safelane.training.reports.seed_stats.mean_interval`).
    """
    from safelane.training.reports.seed_stats import mean_interval

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    by_variant: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in evals:
        by_variant[row["variant"]][int(row["episode"])].append(float(row["mean_return"]))
    for variant, points in sorted(by_variant.items()):
        episodes = np.array(sorted(points))
        values = [points[e] for e in episodes]
        mean = np.array([np.mean(v) for v in values])
        seeds = max(len(v) for v in values)
        ax.plot(episodes, mean, marker="o", markersize=3,
                label=variant if seeds == 1 else f"{variant}: mean of {seeds} seeds")
        if seeds > 1 and all(len(v) == seeds for v in values):
            lo, hi = mean_interval(np.array(values).T)
            ax.fill_between(episodes, lo, hi, alpha=0.2, label=f"{variant}: 95 % interval of the seed mean")
    integer_ticks(ax, [int(r["episode"]) for r in evals])
    ax.set_xlabel("training episode")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    legend_outside(ax)
    save_figure(fig, path)


def seed_curves(series: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str, ylabel: str,
                band_label: str = "band: 95 % interval of the seed mean") -> None:
    """Learning curves: every seed faintly, their mean, and a labelled interval band per variant.

    ``series`` maps a variant to ``(episodes, values)`` with ``values`` ``(seeds, points)``; the band is
    the interval of the mean over seeds (:func:`safelane.training.reports.seed_stats.mean_interval`).
    """
    from safelane.training.reports.seed_stats import mean_interval

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for k, (variant, (episodes, values)) in enumerate(series.items()):
        color = f"C{k}"
        for seed_curve in values:
            ax.plot(episodes, seed_curve, color=color, alpha=0.18, linewidth=0.7)
        ax.plot(episodes, values.mean(axis=0), color=color, linewidth=1.8,
                label=f"{variant}: mean of {len(values)} seeds (thin: each seed)" if len(values) > 1
                else f"{variant} (one seed)")
        if len(values) > 1:
            lo, hi = mean_interval(values)
            ax.fill_between(episodes, lo, hi, color=color, alpha=0.25, linewidth=0,
                            label=band_label if k == 0 else None)
    ax.set_xlabel("training episode")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    legend_outside(ax, ncol=2, fontsize=7)
    save_figure(fig, path)


def collision_bars(rows: list[EvaluationRow], path: Path, title: str = "Collisions per traffic density",
                   ylabel: str = "collision rate (95 % Wilson interval)") -> None:
    """Grouped bars of collision rate per density and policy, with 95 % intervals.

    ``ylabel`` says what the interval is.
    """
    plt = _pyplot()
    policies = sorted({r.policy for r in rows})
    densities = sorted({int(r.traffic) for r in rows})
    width = 0.8 / max(len(policies), 1)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    x = np.arange(len(densities))
    for k, policy in enumerate(policies):
        sel = {int(r.traffic): r for r in rows if r.policy == policy}
        rate = np.array([sel[d].collision_rate if d in sel else np.nan for d in densities])
        ci = [sel[d].collision_ci95 if d in sel else (np.nan, np.nan) for d in densities]
        lo, hi = np.array([c[0] for c in ci]), np.array([c[1] for c in ci])
        err = None if np.isnan(lo).all() else np.clip(np.vstack([rate - lo, hi - rate]), 0.0, None)
        ax.bar(x + (k - (len(policies) - 1) / 2) * width, rate, width, label=policy, yerr=err, capsize=3)
    ax.set_xticks(x, [str(d) for d in densities])
    ax.set_xlabel("traffic vehicles")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    legend_outside(ax)
    save_figure(fig, path)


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
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 3.6))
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
                label=f"mean of {len(curves)} seeds (thin: each)" if len(curves) > 1 else "one seed")
        if key == "cost":
            ax.axhline(limit, color="C3", linestyle="--", label=f"cost limit {limit:g}")
        ax.set_xlabel("training episode")
        ax.set_ylabel(label)
        ax.set_title(f"mean per {block} episodes", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def collision_figure(per_density: list[dict], rule: list[dict], aggregate: list[dict], path: Path,
                     title: str) -> None:
    """The paper's Fig. 5 with honest intervals, each labelled with what it is.

    Left: collision rate per density, a trained variant's bar being the mean over seeds with its 95 %
    seed-bootstrap interval, the scripted rule's (hatched) its episode rate with a Wilson interval.
    Right: every policy over all densities by three estimators: the seed mean and rliable's
    interquartile mean (IQM), each with a stratified seed-bootstrap interval, and the episode-pooled
    rate with its Wilson interval (which treats episodes as independent, so it is too narrow for a
    trained variant).
    """
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12.0, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    rows = [*per_density, *({**r, "collision_ci95": list(r["collision_ci95"])} for r in rule)]
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    densities = sorted({int(r["traffic"]) for r in rows})
    width = 0.8 / max(len(policies), 1)
    x = np.arange(len(densities))
    for k, policy in enumerate(policies):
        sel = {int(r["traffic"]): r for r in rows if r["policy"] == policy}
        rate = np.array([sel[d]["collision_rate"] if d in sel else np.nan for d in densities])
        ci = np.array([sel[d]["collision_ci95"] if d in sel and sel[d]["collision_ci95"] else (np.nan, np.nan)
                       for d in densities], dtype=float)
        err = None if np.isnan(ci).all() else np.clip(np.vstack([rate - ci[:, 0], ci[:, 1] - rate]), 0, None)
        is_rule = policy == "rule"
        left.bar(x + (k - (len(policies) - 1) / 2) * width, rate, width, yerr=err, capsize=3,
                 color=f"C{k}", hatch="//" if is_rule else None, alpha=0.6 if is_rule else 1.0,
                 label="rule (scripted): episode rate, 95 % Wilson" if is_rule
                 else f"{policy}: seed mean, 95 % interval over seeds")
    left.set_xticks(x, [str(d) for d in densities])
    left.set_xlabel("traffic vehicles")
    left.set_ylabel("collision rate")
    left.set_title("per density", fontsize=9)
    left.grid(axis="y", alpha=0.3)
    legend_outside(left, ncol=2)
    estimators = (("mean", "mean_ci95", "o", "seed mean, stratified seed bootstrap"),
                  ("iqm", "iqm_ci95", "D", "IQM (rliable), stratified seed bootstrap"),
                  ("pooled", "pooled_wilson95", "s", "episode-pooled, Wilson (episodes as independent)"))
    names = [a["policy"] for a in aggregate]
    for j, (key, ci_key, marker, label) in enumerate(estimators):
        shown = [(i, a) for i, a in enumerate(aggregate) if a.get(key) is not None]
        for n, (i, a) in enumerate(shown):
            lo, hi = a[ci_key] if a.get(ci_key) else (a[key], a[key])
            right.errorbar([a[key]], [i + (j - 1) * 0.22], xerr=[[a[key] - lo], [hi - a[key]]], fmt=marker,
                           color=f"C{j + 4}", capsize=3, label=label if n == 0 else None)
    right.set_yticks(np.arange(len(names)), names)
    right.invert_yaxis()
    right.set_xlabel("collision rate over all densities (95 % intervals)")
    right.set_title("aggregate, by estimator", fontsize=9)
    right.grid(axis="x", alpha=0.3)
    legend_outside(right, ncol=1)
    fig.suptitle(title)
    save_figure(fig, path)


_COUNTED = {"overrides": "overrides", "violations": "flags"}
"""What a metrics.csv count column counts: a module's replaced actions, or the steps it flagged."""


TD_LOSS_NAMES = {"mse": "squared TD error", "huber": "smooth L1 of the TD error"}
"""``ddqn.loss`` -> how the training figure names the loss."""


def training_curves(metrics: list[dict], path: Path, block: int = 50, loss: str = "mse") -> None:
    """Training over episodes from metrics.csv: return, collision rate, shield overrides, loss, epsilon.

    One panel per quantity (each with its own unit), block means per variant (mean over its seeds;
    thin lines: each seed). ``loss`` is the run's ``ddqn.loss`` (the loss panel's label).
    """
    plt = _pyplot()
    by: dict[tuple[str, int], list[dict]] = defaultdict(list)
    for row in metrics:
        by[(row["variant"], int(row["seed"]))].append(row)
    n = min(len(rows) for rows in by.values())
    block = max(1, min(block, n // 10))
    counted = sorted({k for row in metrics for k in row if k.startswith(("overrides_", "violations_"))
                      and any(float(r.get(k, 0)) for r in metrics)})
    panels = [("total_reward", "episodic return"), ("collision", "collision rate"),
              *((k, f"{k.partition('_')[2]} {_COUNTED[k.partition('_')[0]]} / episode") for k in counted),
              ("mean_loss", f"mean TD loss ({TD_LOSS_NAMES.get(loss, loss)})"),
              ("epsilon", "exploration epsilon")]
    cols, rows = 3, int(np.ceil(len(panels) / 3))
    fig, axes = plt.subplots(rows, cols, figsize=(12.0, 3.2 * rows), squeeze=False)
    variants = list(dict.fromkeys(v for v, _ in by))
    for ax, (key, label) in zip(axes.ravel(), panels, strict=False):
        for c, variant in enumerate(variants):
            curves = []
            for (v, _), rows in by.items():
                if v != variant:
                    continue
                rows = sorted(rows, key=lambda r: int(r["episode"]))[: n - n % block]
                values = np.array([float(r[key]) for r in rows]).reshape(-1, block).mean(axis=1)
                ends = np.arange(1, len(values) + 1) * block
                ax.plot(ends, values, color=f"C{c}", alpha=0.2, linewidth=0.7)
                curves.append(values)
            ax.plot(ends, np.mean(curves, axis=0), color=f"C{c}", linewidth=1.6,
                    label=f"{variant} (mean of {len(curves)} seeds)" if len(curves) > 1
                    else f"{variant} (one seed)")
        ax.set_xlabel("training episode")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.set_axis_off()
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=len(labels),
               frameon=False)
    fig.suptitle(f"Training, mean per {block} episodes (thin: each seed)")
    fig.tight_layout()
    save_figure(fig, path)


def fit_losses(metrics_csv: Path, path: Path, loss_label: str = "smooth L1 of normalized residuals"
               ) -> Path | None:
    """Training and validation loss of a fit from Lightning's CSVLogger file (None if it logged none).

    Args:
        metrics_csv: the CSVLogger's file.
        path: the figure (PNG; a PDF beside it).
        loss_label: what the loss is (the y label), e.g. with the risk head's cross-entropy.
    """
    import csv

    with open(metrics_csv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    series = {name: [(int(r["step"]), float(r[name])) for r in rows if r.get(name) not in (None, "")]
              for name in ("train_loss", "train_epoch_loss", "val_loss")}
    if not any(series.values()):
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for name, label, marker, style in (
            ("train_loss", "training batches (every 50th)", None, "-"),
            ("train_epoch_loss", "training (mean of each epoch)", "s", "--"),
            ("val_loss", "validation (each epoch; EarlyStopping watches it)", "o", "-")):
        if series[name]:
            steps, values = zip(*series[name], strict=True)
            ax.plot(steps, values, marker=marker, markersize=4, linestyle=style, label=label,
                    alpha=0.5 if name == "train_loss" else 1.0)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel(f"loss ({loss_label})")
    ax.set_yscale("log")
    plain_log_ticks(ax.yaxis)
    ax.grid(alpha=0.3)
    legend_outside(ax, ncol=1)
    ax.set_title("Predictor fit")
    return save_figure(fig, path)


def shield_curve(lines: list, path: Path, base: str, agents: int) -> None:
    """Collisions avoided per 1,000 episodes against the source's AUPRC, one point per shield.

    ``lines`` are :class:`~safelane.training.reports.shields.ShieldLine` of one τ; both axes carry their
    95 % t-intervals over agents (one policy: collisions avoided its interval over episodes, the AUPRC
    none); a point without open-loop scores is left out.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.8, 4.4))
    scored = sorted((ln for ln in lines if "auprc" in ln.open_loop),
                    key=lambda ln: ln.open_loop["auprc"].mean)
    markers = "osD^vP*X<>"
    labels: dict[tuple[float, float], list[str]] = defaultdict(list)  # points that coincide share one label
    for i, ln in enumerate(scored):
        x, y = ln.open_loop["auprc"], ln.avoided_per_1000
        xerr = _error_bar(x, bounds=(0.0, 1.0)) if agents > 1 else None
        yerr = _error_bar(y)  # over agents, or over episodes for one policy
        label = short_source(ln.source)
        # past the default cycle's ten colours, the light shades of tab20 (no two points share a colour)
        colour = {} if i < 10 else {"color": plt.get_cmap("tab20")((2 * (i - 10) + 1) % 20)}
        ax.errorbar([x.mean], [y.mean], xerr=xerr, yerr=yerr, fmt=markers[i % len(markers)], capsize=3,
                    label=label, **colour)
        labels[(round(x.mean, 3), round(y.mean, 1))].append(label)
    for i, ((x, y), names) in enumerate(sorted(labels.items())):
        ax.annotate(" = ".join(names), (x, y), fontsize=6, xytext=(4, 4 if i % 2 else -9),
                    textcoords="offset points")
    ax.axhline(0.0, color="grey", linewidth=0.8, linestyle="--")
    ax.set_xlabel("AUPRC of violation within k on the visited states")
    ax.set_ylabel(f"collisions avoided per 1,000 episodes\n(vs {base})")
    tau = {ln.threshold for ln in scored}
    over = f"{agents} agents, 95 % t-intervals" if agents > 1 else \
        "one policy, 95 % intervals over episodes, AUPRC without"
    ax.set_title(f"What prediction buys behind the shield (τ = {', '.join(f'{t:g}' for t in tau)}; {over})",
                 fontsize=9)
    legend_outside(ax)
    save_figure(fig, path)


def short_source(source: str | None) -> str:
    """A source's name with an artifact path cut to its folder (``risk:fit``)."""
    prefix, _, path = str(source).partition(":")
    if prefix in ("risk", "margin") and path.endswith(".safetensors"):
        return f"{prefix}:{Path(path).parent.name or path}"
    return str(source)


def _error_bar(d, bounds: tuple[float, float] | None = None) -> list[list[float]] | None:
    """The ``[[below], [above]]`` error bar of an interval (None where it is undefined).

    ``bounds`` clips it where the quantity cannot leave them (an AUPRC's [0, 1]).
    """
    lo, hi = d.ci95
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return None
    if bounds is not None:
        lo, hi = max(lo, bounds[0]), min(hi, bounds[1])
    return [[max(d.mean - lo, 0.0)], [max(hi - d.mean, 0.0)]]


def shield_fronts(lines: list, base_values: dict[str, float], path: Path, base: str, agents: int = 2) -> None:
    """Each source's safety-speed front over τ: collisions per 1,000 episodes against mean speed."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.8, 4.4))
    by_source: dict[str, list] = defaultdict(list)
    for ln in lines:
        by_source[ln.source].append(ln)
    fronts: dict[tuple, list[str]] = defaultdict(list)   # sources with the same front share one line
    for source, own in sorted(by_source.items(), key=lambda kv: str(kv[0])):
        own = sorted(own, key=lambda ln: ln.threshold)
        key = tuple((ln.threshold, round(ln.values["mean_speed_mps"], 6),
                     round(ln.values["collision_rate"], 6)) for ln in own)
        fronts[key].append(short_source(source))
    for key, names in fronts.items():
        taus, speeds, rates = zip(*key, strict=True)
        rates = [r * 1000 for r in rates]
        ax.plot(speeds, rates, marker="o", markersize=4, label=" = ".join(names))
        for j, (tau, x, y) in enumerate(zip(taus, speeds, rates, strict=True)):  # above, below: no overlap
            ax.annotate(f"τ={tau:g}", (x, y), fontsize=6, xytext=(3, 4 if j % 2 == 0 else -10),
                        textcoords="offset points")
    ax.plot([base_values["mean_speed_mps"]], [base_values["collision_rate"] * 1000], marker="*",
            markersize=12, color="black", linestyle="none", label=f"{base} (base)")
    ax.set_xlabel("mean speed (m/s)")
    ax.set_ylabel("collisions per 1,000 episodes")
    over = "means over agents" if agents > 1 else "one policy: means over its episodes"
    ax.set_title(f"Safety-speed front of each risk source over τ ({over})", fontsize=9)
    legend_outside(ax)
    save_figure(fig, path)
