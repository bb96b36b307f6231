"""``fit-rnn``: train the k-step predictor on a dataset version, report it and freeze it.

The fit itself is :mod:`safelane.training.stages.fitting`; this module is its command line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from safelane.core.options import Command, Session, dump_config, flatten
from safelane.training.runtime.configs import FitConfig

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.training.runtime.records import FitSummary


@dataclass(frozen=True)
class FitOptions:
    """Options of ``safelane fit-rnn``."""

    fit: FitConfig = flatten()
    """The fit."""
    run_dir: Path
    """Run directory (created if needed; a fast-dev-run writes nothing to it)."""
    replace: bool = False
    """Replace the fitted predictor the run directory already holds (refused otherwise)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""
    logger: Literal["csv", "tensorboard"] = "csv"
    """Training logs: csv (RUN_DIR/logs/) or tensorboard (also RUN_DIR/tensorboard/; needs the tensorboard
    extra)."""


def run_command(options: FitOptions, session: Session) -> FitSummary:
    """``safelane fit-rnn``: fit, and write the effective options as ``config.yaml``."""
    from safelane.datasets.opening import store_root
    from safelane.datasets.store import DatasetStore
    from safelane.training.stages.fitting import fit_rnn

    return fit_rnn(options.fit, DatasetStore(store_root(options.store)), options.run_dir,
                   progress=session.progress, replace=options.replace, logger=options.logger,
                   options=dump_config(options))


def render(summary: FitSummary, options: FitOptions) -> str:
    """The fit in a few lines: windows, epochs, test ADE and AUPRC against the physics baselines."""
    if options.fit.fast_dev_run:
        return (f"smoke test passed on {summary.dataset}: one batch of training and validation; "
                "nothing was written")
    if not summary.artifact:
        return f"ddp: this rank trained its share of {summary.dataset}; rank 0 evaluates and writes"
    s = summary.summary
    return "\n".join([
        f"fitted {summary.cell} on {summary.dataset} ({summary.windows['train']:,} training windows) "
        f"in {summary.epochs} epoch(s), {summary.fit_seconds:.0f} s",
        f"  test ADE: model {s['model_ade_m']:.3f} m, constant velocity "
        f"{s['constant_velocity_ade_m']:.3f} m, persistence {s['persistence_ade_m']:.3f} m",
        _auprc_line(s),
        *([f"  risk head: AUPRC {s['model_risk_auprc_within_k']:.3f}, ECE {s['model_risk_ece_within_k']:.4f}"]
          if "model_risk_auprc_within_k" in s else []),
        *([_threshold_line(summary.risk_threshold)] if summary.risk_threshold else []),
        *([f"  K = {s['modes']} trajectories: minADE@K {s['model_min_ade_k_m']:.3f} m, minFDE@K "
           f"{s['model_min_fde_k_m']:.3f} m, brier-minFDE {s['model_brier_min_fde_m']:.3f} m, miss rate "
           f"{s['model_miss_rate_k']:.3f}"] if "modes" in s else []),
        *([f"  the oracle's AUPRC (the limit): {s['oracle_auprc_within_k']:.3f}; share of the gap from "
           "persistence closed: " + ", ".join(f"{n} {s[f'{n}_gap_closed_within_k']:.1%}" for n in
                                            ("model", "model_risk") if f"{n}_gap_closed_within_k" in s)]
          if "oracle_auprc_within_k" in s else []),
        _versus_line(s["model_vs_constant_velocity"]),
        *(f"  note: {note}" for note in summary.notes),
        f"artifact: {summary.artifact}  report: {options.run_dir}/report.md"])


def _auprc_line(s: dict[str, Any]) -> str:
    """Violation-within-k AUPRC of the model and the baselines, or why it is undefined."""
    import math

    if s["model_auprc_within_k"] is None or not math.isfinite(s["model_auprc_within_k"]):
        return "  violation-within-k AUPRC: undefined (no positive windows in the test split)"
    return (f"  violation-within-k AUPRC: model {s['model_auprc_within_k']:.3f}, constant velocity "
            f"{s['constant_velocity_auprc_within_k']:.3f}, persistence {s['persistence_auprc_within_k']:.3f}")


def _versus_line(vs: dict[str, Any]) -> str:
    """Model vs constant velocity, each difference with its paired episode-bootstrap interval."""
    ade, auprc = vs["ade"], vs["auprc_within_k"]
    auprc_text = auprc["verdict"] if auprc["verdict"].startswith("undefined") else \
        f"{auprc['difference']:+.3f} [{auprc['ci95'][0]:+.3f}, {auprc['ci95'][1]:+.3f}] {auprc['verdict']}"
    return (f"  vs constant velocity (95 % episode bootstrap): ADE {ade['difference']:+.3f} m "
            f"[{ade['ci95'][0]:+.3f}, {ade['ci95'][1]:+.3f}] {ade['verdict']}; AUPRC {auprc_text}")


def _threshold_line(t: dict[str, Any]) -> str:
    if t["threshold"] is None:
        return (f"  risk flag threshold: none reaches precision {t['precision_target']:.2f} on the "
                "validation split (train-agent --learned-signal risk then needs --risk-threshold)")
    return (f"  risk flag threshold {t['threshold']:.4f}: precision {t['precision']:.3f}, recall "
            f"{t['recall']:.3f} on the validation split (target precision {t['precision_target']:.2f})")


COMMAND = Command(
    threads=True,
    config=FitOptions, run=run_command, render=render,
    description="Train the k-step predictor (history h of states and actions -> the next k states) on a "
                "dataset version with Lightning: episode-aware windows split by episode, normalization "
                "from the training split, ModelCheckpoint and EarlyStopping on the validation loss, "
                "CSVLogger. Writes RUN_DIR/config.json, config.yaml (these options), logs/, checkpoints/, "
                "the accuracy report (report.json, report.md, figures as PNG and PDF: model vs "
                "persistence, constant velocity and IDM on the test split, verdicts from paired "
                "episode-bootstrap intervals), loss.png (training and validation loss) and the frozen "
                "artifact RUN_DIR/predictor.safetensors (replaced only when the fit finishes). "
                "--logger tensorboard adds RUN_DIR/tensorboard/.",
)
"""``safelane fit-rnn``."""
