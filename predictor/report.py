"""The accuracy report: the model and the physics baselines on the same windows, and who wins.

:func:`build_report` scores every method with :func:`~safelane.predictor.metrics.evaluate_predictions`
and names the winner at each horizon step (lowest gap displacement error, lowest RMSE per feature
group, highest AUPRC) only where a paired episode-bootstrap interval separates it from every other
method; otherwise the step is a tie (:mod:`safelane.predictor.verdicts`). :func:`write_report` writes
``report.json`` (machine-readable), ``report.md`` (tables) and the figures of
:mod:`safelane.predictor.plots` (PNG and PDF).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Final

import numpy as np

from safelane.core.definitions import FEATURE_NAMES, slot_index
from safelane.core.fileio import write_text_atomic
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import static_margin

from .baselines import constant_velocity, idm, persistence
from .metrics import comparable_mask, evaluate_predictions, ranked_counts
from .modes_report import mode_metrics, modes_markdown
from .oracle_report import OracleWindows, oracle_markdown, oracle_section, risk_markdown, risk_section
from .verdicts import N_BOOT, all_verdicts, bootstrap_statistics, compare, interval

BASELINES: Final = ("persistence", "constant_velocity", "idm")
PR_POINTS: Final = 100
"""Points kept per precision-recall curve in report.json."""


def baseline_predictions(states: np.ndarray, horizon: int, cfg: HighwayConfig,
                         actions: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Predictions of the physics baselines for windows ``states (n, h, 20)``.

    IDM needs the windows' executed ``actions (n, h)`` and is left out without them.
    """
    out = {"persistence": persistence(states, horizon),
           "constant_velocity": constant_velocity(states, horizon, cfg.dt_s, cfg.sensing_range_m)}
    if actions is not None:
        out["idm"] = idm(states, actions, horizon, cfg)
    return out


PLOTTED_INTERVALS = ("gap_displacement", "dv_rmse", "violation_at_step_auprc")
"""Statistics whose per-method, per-step episode-bootstrap intervals the report keeps (the horizon figure
draws them as bands)."""


def build_report(predictions: dict[str, np.ndarray], states: np.ndarray, targets: np.ndarray,
                 cfg: HighwayConfig, info: dict[str, Any], oracle: OracleWindows | None = None,
                 risk: np.ndarray | None = None,
                 modes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                 groups: np.ndarray | None = None, actions: np.ndarray | None = None) -> dict[str, Any]:
    """Metrics of every method on the same windows, per-step verdicts from intervals and a summary.

    Args:
        predictions: method name -> ``(n, k, 20)`` predicted physical states (``model`` first).
        states: ``(n, h, 20)`` history windows.
        targets: ``(n, k, 20)`` true future states.
        cfg: the environment (dt, sensing range, the rule).
        info: what was evaluated (dataset id, predictor, split), copied into the report.
        oracle: the simulator oracle's columns for the same windows, if the version has them (the
            report then gains an ``oracle`` section: :mod:`safelane.predictor.oracle_report`).
        risk: the model's risk-head probabilities ``(n, k + 1)``, if it has one (a ``risk_head``
            section).
        modes: the model's K trajectories, their probabilities and gap scales (``FrozenPredictor.
            predict_modes``), if it has K > 1 (a ``modes`` section,
            :mod:`safelane.predictor.modes_report`).
        groups: the episode of each window, the unit of the bootstrap (None: each window its own).
        actions: the windows' executed actions ``(n, h)``, summarized in ``test_data``.
    """
    last = states[:, -1]
    mask = comparable_mask(last, targets, cfg.sensing_range_m)
    violations = static_margin(targets, cfg) <= 0
    labels = violations.any(axis=1)
    methods = {}
    for name, pred in predictions.items():
        m = evaluate_predictions(pred, last, targets, cfg)
        m["feature_rmse_last_step"] = _feature_rmse(pred[:, -1], targets[:, -1], mask[:, -1])
        m["pr_curve_within_k"] = pr_curve(labels, -static_margin(pred, cfg).min(axis=1))
        methods[name] = m
    point, draws = bootstrap_statistics(predictions, last, targets, cfg, groups)
    for name, m in methods.items():  # each method's own 95 % intervals, per step (the figures' bands)
        m["ci95_per_step"] = {key: [list(interval(column)) for column in draws[name][key].T]
                              for key in PLOTTED_INTERVALS}
    verdicts = all_verdicts(list(predictions), point, draws)
    report = {**info, "windows": int(len(states)), "history": int(states.shape[1]),
              "horizon": int(targets.shape[1]), "dt_s": cfg.dt_s, "methods": methods,
              "units": {"bootstrap": "episode" if groups is not None else "window",
                        "n": int(len(np.unique(groups))) if groups is not None else int(len(states)),
                        "replicates": N_BOOT},
              "winners": {key: [v["label"] for v in steps] for key, steps in verdicts.items()},
              "verdicts": verdicts}
    report["summary"] = summary(methods, point, draws)
    report["trajectories"] = sampled_trajectories(predictions, states, targets, cfg.sensing_range_m)
    report["test_data"] = window_summary(states, actions, cfg.sensing_range_m, targets)
    if "model" in predictions:
        report["model_trajectory"] = mode_metrics(predictions["model"][:, None], np.ones((len(last), 1)),
                                                  last, targets, cfg)
    if modes is not None:
        report["modes"] = mode_metrics(modes[0], modes[1], last, targets, cfg, modes[2])
        m = report["modes"]
        report["summary"].update(modes=m["modes"], model_min_ade_k_m=m["min_ade_m"],
                                 model_min_fde_k_m=m["min_fde_m"], model_brier_min_fde_m=m["brier_min_fde_m"],
                                 model_miss_rate_k=m["miss_rate"])
    if risk is not None:
        report["risk_head"] = risk_section(risk, violations)
        w = report["risk_head"]["within_k"]
        report["summary"].update(model_risk_auprc_within_k=w["auprc"], model_risk_ece_within_k=w["ece"])
    if oracle is not None:
        report["oracle"] = oracle_section(oracle, violations, mask, targets, methods, report.get("risk_head"))
        report["summary"]["oracle_auprc_within_k"] = report["oracle"]["within_k"]["auprc"]
        shares = report["oracle"]["gap_closed_within_k"]
        for name in ("model", "model_risk"):
            if name in shares:
                report["summary"][f"{name}_gap_closed_within_k"] = shares[name]
    return report


def summary(methods: dict[str, dict], point: dict, draws: dict) -> dict[str, Any]:
    """The deployment question: is the model better than constant velocity, by paired intervals?

    ``model_vs_constant_velocity`` holds the differences (model − constant velocity) with their 95 %
    episode-bootstrap intervals and a verdict word each (better / worse / tie); "beats" is true only
    where the interval says better (at every step, for the per-step ADE).
    """
    out: dict[str, Any] = {f"{n}_ade_m": m["displacement"]["ade"] for n, m in methods.items()}
    out.update({f"{n}_auprc_within_k": m["rule"]["within_k"]["auprc"] for n, m in methods.items()})
    if "model" in methods:
        cv = "constant_velocity"
        k = len(point["model"]["gap_displacement"])
        steps = [compare("model", cv, point, draws, "gap_displacement", j) for j in range(k)]
        vs = {"ade": compare("model", cv, point, draws, "ade", 0),
              "auprc_within_k": compare("model", cv, point, draws, "violation_within_k_auprc", 0),
              "gap_displacement_per_step": steps}
        out["model_vs_constant_velocity"] = vs
        out["beats_constant_velocity_ade_every_step"] = all(v["verdict"] == "better" for v in steps)
        out["beats_constant_velocity_auprc_within_k"] = vs["auprc_within_k"]["verdict"] == "better"
    return out


TRAJECTORY_SAMPLES: Final = 6
"""Test windows whose futures are drawn in trajectories.png."""


def sampled_trajectories(predictions: dict[str, np.ndarray], states: np.ndarray, targets: np.ndarray,
                         range_m: float, samples: int = TRAJECTORY_SAMPLES, seed: int = 0
                         ) -> dict[str, Any]:
    """History, true and predicted future of the gap ahead (FC dx) for a few sampled windows.

    The windows are drawn at random (seeded: the same every time) among those with a vehicle ahead
    throughout.
    """
    col = slot_index("FC", "dx")
    seen = np.flatnonzero((np.abs(states[:, :, col]) < range_m).all(axis=1)
                          & (np.abs(targets[:, :, col]) < range_m).all(axis=1))
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(seen, size=min(samples, len(seen)), replace=False)) if len(seen) else seen

    def rounded(values: np.ndarray) -> list:
        return np.round(np.asarray(values, np.float64), 3).tolist()

    return {"feature": FEATURE_NAMES[col], "windows": chosen.tolist(),
            "history": rounded(states[chosen, :, col]), "future": rounded(targets[chosen, :, col]),
            "methods": {name: rounded(pred[chosen, :, col]) for name, pred in predictions.items()}}


def window_summary(states: np.ndarray, actions: np.ndarray | None, range_m: float,
                   targets: np.ndarray | None = None, bins: int = 40) -> dict[str, Any]:
    """What the windows hold, for test_data.png.

    Histograms of the gap and the time to collision ahead at the windows' last step and of the
    minimum gap ahead over their k future steps (``targets``), and the executed actions' counts.
    """
    last = states[:, -1].astype(np.float64)
    col = slot_index("FC", "dx")
    dx, dv = last[:, col], last[:, slot_index("FC", "dv")]
    ahead = np.abs(dx) < range_m
    closing = ahead & (dv < 0)
    ttc = np.clip(dx[closing] / -dv[closing], 0.0, 30.0)

    def hist(values: np.ndarray, lo: float, hi: float, share: float) -> dict[str, Any]:
        counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
        return {"counts": counts.tolist(), "edges": np.round(edges, 3).tolist(), "share": float(share)}

    n = max(len(last), 1)
    actions_count = np.bincount(np.asarray(actions, np.int64).ravel(), minlength=8).tolist() \
        if actions is not None else [0] * 8
    out = {"windows": int(len(last)), "gap_m": hist(dx[ahead], 0.0, range_m, ahead.sum() / n),
           "ttc_s": hist(ttc, 0.0, 30.0, closing.sum() / n), "actions": actions_count}
    if targets is not None:
        future = np.where(np.abs(targets[:, :, col]) < range_m, targets[:, :, col], np.inf).min(axis=1)
        seen = np.isfinite(future)
        out["min_gap_m"] = hist(future[seen], 0.0, range_m, seen.sum() / n)
    return out


def pr_curve(labels: np.ndarray, scores: np.ndarray, points: int = PR_POINTS) -> dict[str, list[float]]:
    """Precision and recall at up to ``points`` distinct thresholds (descending score), for plotting."""
    labels = np.asarray(labels, bool)
    if not labels.any():
        return {"precision": [], "recall": []}
    finite = np.clip(np.where(np.isfinite(scores), scores, -1e6), -1e6, 1e6)
    tps, fps = ranked_counts(labels, finite)
    precision = tps / (tps + fps)
    recall = tps / labels.sum()
    keep = np.unique(np.linspace(0, len(tps) - 1, min(points, len(tps))).astype(int))
    return {"precision": precision[keep].round(5).tolist(), "recall": recall[keep].round(5).tolist()}


def _feature_rmse(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> list[float]:
    err = np.where(mask, (np.asarray(pred, np.float64) - target) ** 2, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(err.sum(0) / mask.sum(0)).tolist()


def write_report(report: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """Write report.json, report.md and the PNGs into ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "report.json", out / "report.md"]
    write_text_atomic(paths[0], json.dumps(_jsonable(report), indent=1, allow_nan=False) + "\n")
    write_text_atomic(paths[1], markdown(report))
    from .plots import (
        plot_error_vs_horizon,
        plot_feature_errors,
        plot_pr_curve,
        plot_reliability,
        plot_test_data,
        plot_trajectories,
    )

    paths += [plot_error_vs_horizon(report, out / "error_vs_horizon.png"),
              plot_pr_curve(report, out / "pr_curve.png"),
              plot_feature_errors(report, out / "feature_errors.png"),
              plot_trajectories(report, out / "trajectories.png"),
              plot_test_data(report, out / "test_data.png")]
    if "oracle" in report or "risk_head" in report:
        paths.append(plot_reliability(report, out / "reliability.png"))
    return paths


def _jsonable(value: Any) -> Any:
    """NaN and infinities become null (strict JSON)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _fmt(value: float, digits: int = 3) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def markdown(report: dict[str, Any]) -> str:
    """The report as Markdown tables (one row per method, one column per horizon step)."""
    methods, win = report["methods"], report["winners"]
    k = report["horizon"]
    head = "| method | " + " | ".join(f"j={j + 1}" for j in range(k)) + " |\n|---|" + "---|" * k + "\n"
    lines = [f"# Predictor accuracy on {report.get('dataset', '?')}", "",
             f"{report['windows']:,} windows ({report.get('split', 'all')}), history {report['history']}, "
             f"horizon {k}, dt {report['dt_s']} s. Predictor: {report.get('predictor', '?')}.", ""]

    def table(title: str, get, winner_key: str) -> None:
        lines.extend([f"## {title}", "", head.rstrip("\n")])
        for name, m in methods.items():
            lines.append(f"| {name} | " + " | ".join(_fmt(v) for v in get(m)) + " |")
        lines.append("| **best** | " + " | ".join(win[winner_key]) + " |")
        lines.append("")

    table("Gap displacement |dx error| [m] (ADE = mean over steps)", lambda m: m["displacement"]["per_step"],
          "gap_displacement")
    for group in methods[next(iter(methods))]["groups"]:
        table(f"RMSE of {group}", lambda m, g=group: m["groups"][g]["rmse"], f"{group}_rmse")
    table("Rule violation at step j: AUPRC (score = -predicted margin)",
          lambda m: [s["auprc"] for s in m["rule"]["at_step"]], "violation_at_step_auprc")
    lines.extend(["## Violation within k", "",
                  "| method | ADE [m] | FDE [m] | miss rate | precision | recall | F1 | AUPRC | recall at "
                  "precision 0.8 | Brier |", "|---|---|---|---|---|---|---|---|---|---|"])
    for name, m in methods.items():
        d, w = m["displacement"], m["rule"]["within_k"]
        lines.append(f"| {name} | {_fmt(d['ade'])} | {_fmt(d['fde'])} | {_fmt(d['miss_rate'])} | "
                     f"{_fmt(w['precision'])} | {_fmt(w['recall'])} | {_fmt(w['f1'])} | {_fmt(w['auprc'])} | "
                     f"{_fmt(w.get('recall_at_p80', float('nan')))} | {_fmt(w['brier'], 4)} |")
    first = methods[next(iter(methods))]["rule"]["within_k"]
    lines.extend(["", f"{first['positives']:,} of {first['n']:,} windows violate the rule within k; "
                      f"best AUPRC: {win['violation_within_k_auprc'][0]}.", ""])
    units = report["units"]
    lines.append(f"Verdicts (**best** rows, \"better\", \"tie\") come from paired 95 % bootstrap "
                 f"intervals over {units['n']:,} {units['bootstrap']}s ({units['replicates']} replicates): a "
                 "method is best only where its interval against every other excludes zero; otherwise the "
                 "methods it cannot be told from tie with it.")
    s = report["summary"]
    if "model_vs_constant_velocity" in s:
        vs = s["model_vs_constant_velocity"]

        def said(v: dict, unit: str = "", digits: int = 3) -> str:
            if v["verdict"].startswith("undefined"):
                return f"**{v['verdict']}**"
            lo, hi = v["ci95"]
            return (f"{v['difference']:+.{digits}f}{unit} [{_fmt(lo, digits)}, {_fmt(hi, digits)}]: "
                    f"**{v['verdict']}**")

        lines.extend(["", "Model vs constant velocity (model − constant velocity): "
                          f"ADE {said(vs['ade'], ' m')}; "
                          f"violation-within-k AUPRC {said(vs['auprc_within_k'])}; better at every step's "
                          f"gap displacement: **{s['beats_constant_velocity_ade_every_step']}**."])
    if "modes" in report:
        lines.extend(["", *modes_markdown(report["modes"], report["model_trajectory"], _fmt)[:-1]])
    if "risk_head" in report:
        lines.extend(["", *risk_markdown(report["risk_head"], _fmt)[:-1]])
    if "oracle" in report:
        lines.extend(["", *oracle_markdown(report["oracle"], _fmt)[:-1]])
    elif report.get("oracle_note"):
        lines.extend(["", f"Oracle: {report['oracle_note']}."])
    if "candidates" in report:
        lines.extend(["", candidates_line(report["candidates"])])
    if report.get("lineage"):
        chain = " <- ".join(f"{c['artifact']} ({c['dataset']})" for c in report["lineage"])
        lines.extend(["", f"Lineage: {chain}."])
    figures = "error_vs_horizon.png, pr_curve.png, feature_errors.png, trajectories.png, test_data.png" + \
        (", reliability.png" if "oracle" in report or "risk_head" in report else "")
    lines.extend(["", f"Figures: {figures} (each also as PDF).", ""])
    return "\n".join(lines)


def candidates_line(c: dict) -> str:
    """How the artifact ranks the 8 candidates, in one line of the report.

    >>> candidates_line({"head": "per-action", "executed_auprc": 0.6})
    'Candidates (per-action): executed-action AUPRC 0.600.'
    """
    parts = []
    if "executed_auprc" in c:
        parts.append(f"executed-action AUPRC {_fmt(c['executed_auprc'], 3)}")
    if "counterfactual_auprc" in c:
        parts.append(f"counterfactual AUPRC {_fmt(c['counterfactual_auprc'], 3)} (all 8 candidates of "
                     f"{c['labelled_windows']:,} labelled windows, against the version's oracle labels)")
    return f"Candidates ({c['head']}): " + "; ".join(parts) + "."


assert len(FEATURE_NAMES) == 20
