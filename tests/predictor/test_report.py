"""The accuracy report: every method on the same windows, winners per step, files on disk."""

import json

import numpy as np

from safelane.predictor.report import baseline_predictions, build_report, pr_curve, write_report
from safelane.rl.highway.config import HighwayConfig


def constant_velocity_windows(n=40, h=4, k=3):
    """Windows whose single front vehicle closes at a constant speed (some end up too close)."""
    rng = np.random.default_rng(0)
    dx0 = rng.uniform(10, 60, n)
    dv = rng.uniform(-6, 1, n)
    t = np.arange(h + k)
    seq = np.tile(np.r_[1.8, 27.0, [0, 0, 0.0] + [120.0, 5.0, 0.0] * 5], (n, h + k, 1)).astype(np.float32)
    seq[:, :, 5] = dx0[:, None] + dv[:, None] * t                      # FC dx, dt = 1 s
    seq[:, :, 6] = dv[:, None]
    seq[:, :, 2] = 120.0                                                 # FL empty
    return seq[:, :h], seq[:, h:]


def test_constant_velocity_wins_on_constant_velocity_data(tmp_path):
    cfg = HighwayConfig()
    states, targets = constant_velocity_windows()
    preds = baseline_predictions(states, 3, cfg)
    noisy = preds["constant_velocity"] + np.float32(0.5)
    report = build_report({"model": noisy, **preds}, states, targets, cfg, {"dataset": "x@v1"})
    cv = report["methods"]["constant_velocity"]
    assert max(cv["displacement"]["per_step"]) < 1e-4
    assert report["winners"]["gap_displacement"] == ["constant_velocity"] * 3
    assert report["summary"]["beats_constant_velocity_ade_every_step"] is False
    assert np.isclose(report["methods"]["model"]["displacement"]["ade"], 0.5, atol=1e-4)
    paths = write_report(report, tmp_path)
    assert [p.name for p in paths] == ["report.json", "report.md", "error_vs_horizon.png", "pr_curve.png",
                                       "feature_errors.png", "trajectories.png", "test_data.png"]
    assert all(p.stat().st_size > 0 and p.with_suffix(".pdf").stat().st_size > 0 for p in paths[2:])
    assert all(p.stat().st_size > 0 for p in paths)
    loaded = json.loads((tmp_path / "report.json").read_text())     # strict JSON: NaN became null
    assert loaded["methods"]["model"]["groups"]["dx"]["rmse"][0] is not None
    assert "| **best** | constant_velocity |" in (tmp_path / "report.md").read_text()


def test_pr_curve_ends_at_full_recall():
    labels = np.array([1, 0, 1, 0, 0])
    curve = pr_curve(labels, np.array([0.9, 0.8, 0.7, 0.2, 0.1]))
    assert curve["recall"][-1] == 1.0 and curve["precision"][0] == 1.0
    assert pr_curve(np.zeros(3, bool), np.zeros(3)) == {"precision": [], "recall": []}


def test_the_oracle_row_places_every_method_on_the_way_to_the_limit(tmp_path):
    from safelane.predictor.oracle_report import OracleWindows
    from safelane.rl.highway.safety_rule import static_margin

    cfg = HighwayConfig()
    states, targets = constant_velocity_windows()
    preds = baseline_predictions(states, 3, cfg)
    violations = static_margin(targets, cfg) <= 0
    assert 0 < violations.any(axis=1).sum() < len(states)
    # an oracle that knows the future: probability 1 exactly where the rule will fail
    oracle = OracleWindows(violations.astype(np.float32), violations.any(axis=1).astype(np.float32),
                           targets.astype(np.float64), samples=64)
    report = build_report({"model": preds["constant_velocity"], **preds}, states, targets, cfg,
                          {"dataset": "x@v1"}, oracle)
    section = report["oracle"]
    assert section["within_k"]["auprc"] == 1.0 and section["within_k"]["ece"] == 0.0
    assert section["at_step_auprc"] == [1.0 if violations[:, j].any() else 0.0 for j in range(3)]
    assert section["mean_future_displacement"]["ade"] == 0.0
    assert section["gap_closed_within_k"]["persistence"] == 0.0
    cv_share = section["gap_closed_within_k"]["constant_velocity"]
    assert report["summary"]["model_gap_closed_within_k"] == cv_share
    auprc = {n: m["rule"]["within_k"]["auprc"] for n, m in report["methods"].items()}
    assert np.isclose(cv_share, (auprc["constant_velocity"] - auprc["persistence"])
                      / (1.0 - auprc["persistence"]))
    paths = write_report(report, tmp_path)
    assert paths[-1].name == "reliability.png" and paths[-1].stat().st_size > 0
    text = (tmp_path / "report.md").read_text()
    assert "## The limit: the simulator oracle" in text and "| persistence | 0.000 |" in text


def test_a_report_without_oracle_columns_has_no_oracle_row():
    cfg = HighwayConfig()
    states, targets = constant_velocity_windows()
    report = build_report(baseline_predictions(states, 3, cfg), states, targets, cfg, {})
    assert "oracle" not in report and "oracle_auprc_within_k" not in report["summary"]


def test_no_positive_windows_make_the_auprc_verdict_undefined_not_a_tie(tmp_path):
    """Every front vehicle far and opening: no window violates the rule, so no AUPRC is defined."""
    cfg = HighwayConfig()
    states, targets = constant_velocity_windows()
    states, targets = states.copy(), targets.copy()
    states[:, :, 5], targets[:, :, 5] = 110.0, 110.0
    states[:, :, 6], targets[:, :, 6] = 0.0, 0.0
    preds = baseline_predictions(states, 3, cfg)
    report = build_report({"model": preds["constant_velocity"] + np.float32(0.5), **preds}, states, targets,
                          cfg, {"dataset": "x@v1"})
    vs = report["summary"]["model_vs_constant_velocity"]["auprc_within_k"]
    assert vs["verdict"] == "undefined (no positive windows)"
    assert report["winners"]["violation_within_k_auprc"] == ["undefined (no positive windows)"]
    write_report(report, tmp_path)
    text = (tmp_path / "report.md").read_text()
    assert "AUPRC **undefined (no positive windows)**" in text and "+nan" not in text
    from safelane.training.fit_rnn import _auprc_line, _versus_line

    assert _auprc_line(report["summary"]).endswith("undefined (no positive windows in the test split)")
    assert _versus_line(report["summary"]["model_vs_constant_velocity"]).endswith(
        "AUPRC undefined (no positive windows)")
