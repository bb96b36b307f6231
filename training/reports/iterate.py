"""Per-iteration table and plot of ``iterate``: predictor accuracy (held-out and drift) and the agent."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from safelane.core.figures import legend_outside, pyplot, save_figure
from safelane.core.fileio import write_text_atomic
from safelane.rl.agent.evaluation import wilson_interval

COLUMNS = ("iteration", "dataset", "artifact", "holdout_model_ade_m", "holdout_cv_ade_m",
           "holdout_model_auprc", "drift_prev_model_ade_m", "drift_cv_ade_m", "eval_collision_rate",
           "eval_ci_lo", "eval_ci_hi", "eval_mean_return")


def rows(state: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per finished iteration."""
    out = []
    for it in state["iterations"]:
        if "evaluate" not in it:
            continue
        hold, drift, ev = it["holdout_metrics"], it["drift"], it["evaluate"]
        lo, hi = wilson_interval(ev["collisions"], ev["episodes"])
        out.append({"iteration": it["iteration"], "dataset": it["dataset"], "artifact": it["fit"]["artifact"],
                    "holdout_model_ade_m": hold["model_ade_m"],
                    "holdout_cv_ade_m": hold["constant_velocity_ade_m"],
                    "holdout_model_auprc": hold["model_auprc_within_k"],
                    "drift_prev_model_ade_m": drift["model_ade_m"],
                    "drift_cv_ade_m": drift["constant_velocity_ade_m"],
                    "eval_collision_rate": ev["collision_rate"], "eval_ci_lo": lo, "eval_ci_hi": hi,
                    "eval_mean_return": ev["mean_return"]})
    return out


def write_iterate_report(run_dir: Path, state: dict[str, Any]) -> None:
    """iterations.csv, iterations.md and iterations.png in ``run_dir``."""
    table = rows(state)
    if not table:
        return
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(table)
    write_text_atomic(run_dir / "iterations.csv", buf.getvalue())
    lines = ["# iterate: per-iteration predictor accuracy and agent evaluation", "",
             "Held-out: a fixed dataset never trained on. Drift: the previous predictor on the newest "
             "policy's data, before it was fine-tuned on it.", "",
             "| iteration | dataset | held-out ADE model / CV [m] | held-out AUPRC | drift ADE prev model "
             "/ CV [m] | collision rate [95 % CI] | return |", "|---:|---|---|---:|---|---|---:|"]
    for r in table:
        lines.append(f"| {r['iteration']} | {r['dataset']} | {r['holdout_model_ade_m']:.3f} / "
                     f"{r['holdout_cv_ade_m']:.3f} | {_fmt(r['holdout_model_auprc'])} | "
                     f"{r['drift_prev_model_ade_m']:.3f} / {r['drift_cv_ade_m']:.3f} | "
                     f"{r['eval_collision_rate']:.3f} [{r['eval_ci_lo']:.3f}, {r['eval_ci_hi']:.3f}] | "
                     f"{r['eval_mean_return']:.1f} |")
    lines += ["", "Lineage: " + " -> ".join(r["artifact"] for r in table), ""]
    write_text_atomic(run_dir / "iterations.md", "\n".join(lines))
    _plot(table, run_dir / "iterations.png")


def _fmt(value) -> str:
    return "-" if value is None or value != value else f"{value:.3f}"


def _plot(table: list[dict[str, Any]], path: Path) -> None:
    """Four panels, one quantity each: held-out ADE, drift ADE, collision rate and return per iteration."""
    plt = pyplot()
    k = [r["iteration"] for r in table]
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    panels = ((axes[0], "held-out ADE [m]", (("holdout_model_ade_m", "model", "o", "-"),
                                             ("holdout_cv_ade_m", "constant velocity", "o", "--"))),
              (axes[1], "ADE on the newest policy's data [m]",
               (("drift_prev_model_ade_m", "previous model (before fine-tuning)", "s", "-"),
                ("drift_cv_ade_m", "constant velocity", "o", "--"))))
    for ax, label, lines in panels:
        for key, name, marker, style in lines:
            ax.plot(k, [r[key] for r in table], marker=marker, linestyle=style, label=name)
        ax.set_ylabel(label)
        legend_outside(ax, ncol=1)
    rate = [r["eval_collision_rate"] for r in table]
    err = [[r["eval_collision_rate"] - r["eval_ci_lo"] for r in table],
           [r["eval_ci_hi"] - r["eval_collision_rate"] for r in table]]
    axes[2].errorbar(k, rate, yerr=err, marker="o", capsize=3)
    axes[2].set_ylabel("evaluation collision rate (95 % Wilson)")
    axes[3].plot(k, [r["eval_mean_return"] for r in table], marker="o", color="C2")
    axes[3].set_ylabel("evaluation mean return")
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.set_xticks(k)
        ax.grid(alpha=0.3)
    fig.suptitle("iterate: the predictor and the agent per iteration")
    save_figure(fig, path)
