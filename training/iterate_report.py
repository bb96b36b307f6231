"""Per-iteration table and plot of ``iterate``: predictor accuracy (held-out and drift) and the agent."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = [r["iteration"] for r in table]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110)
    axes[0].plot(k, [r["holdout_model_ade_m"] for r in table], marker="o", label="model, held-out")
    axes[0].plot(k, [r["holdout_cv_ade_m"] for r in table], marker="o", ls="--",
                 label="constant velocity, held-out")
    axes[0].plot(k, [r["drift_prev_model_ade_m"] for r in table], marker="s",
                 label="previous model, newest data")
    axes[0].set_ylabel("ADE [m]")
    rate = [r["eval_collision_rate"] for r in table]
    err = [[r["eval_collision_rate"] - r["eval_ci_lo"] for r in table],
           [r["eval_ci_hi"] - r["eval_collision_rate"] for r in table]]
    axes[1].errorbar(k, rate, yerr=err, marker="o", capsize=3)
    axes[1].set_ylabel("evaluation collision rate (95 % CI)")
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.set_xticks(k)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
