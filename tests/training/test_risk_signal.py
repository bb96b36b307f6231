"""The risk-aware learned module end to end: fit-rnn records a flag threshold chosen on the validation
split, train-agent flags by the risk head with it (or a given one), and bad combinations are refused."""

import csv
import json

import numpy as np
import pytest

from safelane.datasets.store import DatasetStore
from safelane.predictor.artifact import FrozenPredictor
from safelane.predictor.data import load_windows
from safelane.predictor.metrics import threshold_for_precision
from safelane.rl.highway.safety_rule import static_margin
from safelane.training.runtime.configs import FitConfig
from safelane.training.stages.fitting import fit_rnn

from ..conftest import run_cli

TRAIN = ("--episodes", "2", "--eval-every", "2", "--eval-episodes", "1", "--ddqn.learning-starts", "50")


@pytest.fixture(scope="module")
def fits(tmp_path_factory, rollout_store, point_fit):
    store = DatasetStore(rollout_store)
    risk = fit_rnn(FitConfig("roll", hidden=8, max_epochs=1, risk_head=True, risk_precision=0.5), store,
                   tmp_path_factory.mktemp("risk"), progress=False)
    return store, risk, point_fit


def test_the_recorded_threshold_is_the_validation_split_s_own(fits):
    store, risk, _ = fits
    frozen = FrozenPredictor.load(risk.artifact)
    recorded = frozen.risk_threshold
    assert recorded == risk.risk_threshold and recorded["split"] == "validation"
    assert recorded["precision_target"] == 0.5
    data = load_windows(store, "roll@v1", 10, 5)
    val = data.windows.split((0.8, 0.1, 0.1), seed=0)[1]
    batch = data.windows.get(val)
    labels = (static_margin(batch.targets, data.highway) <= 0).any(axis=1)
    scores = frozen.predict_risk(batch.states, batch.actions)[:, -1]
    again = threshold_for_precision(labels, scores, 0.5)
    assert recorded == {**again, "split": "validation"} and recorded["windows"] == len(val)
    if recorded["threshold"] is not None:
        flagged = scores >= recorded["threshold"]
        assert labels[flagged].mean() >= 0.5 and recorded["recall"] == labels[flagged].sum() / labels.sum()


def violations(run_dir):
    with open(run_dir / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return sum(int(r["violations_dynamic"]) for r in rows), sum(int(r["length"]) for r in rows)


@pytest.mark.parametrize(("threshold", "expect"), [("0", "every"), ("1", "none")])
def test_train_agent_flags_by_the_risk_head(fits, tmp_path, threshold, expect):
    _, risk, _ = fits
    run = tmp_path / "run"
    r = run_cli("train-agent", "--safety", "both", "--predictor", risk.artifact, "--learned-signal", "risk",
                "--risk-threshold", threshold, *TRAIN, "--run-dir", str(run), "--json")
    assert r.returncode == 0, r.stderr
    flagged, steps = violations(run)
    assert flagged == (steps if expect == "every" else 0)
    assert json.loads((run / "config.json").read_text())["learned"]["risk_threshold"] == float(threshold)


def test_the_recorded_threshold_is_used_unless_one_is_given(fits, tmp_path):
    from safelane.rl.agent.config import LearnedSafetyConfig
    from safelane.rl.highway.config import HighwayConfig
    from safelane.shield.learned import load_learned_safety

    _, risk, _ = fits
    module = load_learned_safety(risk.artifact, HighwayConfig(), 10.0, 1, LearnedSafetyConfig(signal="risk"))
    if risk.risk_threshold["threshold"] is None:
        pytest.skip("no threshold reached the precision on this tiny validation split")
    assert module.risk_threshold == risk.risk_threshold["threshold"]
    given = load_learned_safety(risk.artifact, HighwayConfig(), 10.0, 1,
                                LearnedSafetyConfig(signal="risk", risk_threshold=0.25))
    assert given.risk_threshold == 0.25 and not given.proportional


@pytest.mark.parametrize(("args", "message"), [
    (("--learned-signal", "risk"), "risk head"),
    (("--risk-threshold", "0.5"), "only used with learned signal 'risk'"),
    (("--learned-signal", "risk", "--risk-threshold", "1.5"), "risk_threshold must be in"),
])
def test_bad_risk_options_are_one_line_errors(fits, tmp_path, args, message):
    _, _, point = fits
    r = run_cli("train-agent", "--safety", "both", "--predictor", point.artifact, *args, *TRAIN,
                "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run" / "checkpoint.json").exists()


def test_risk_options_need_the_both_variant(tmp_path):
    r = run_cli("train-agent", "--safety", "handcrafted", "--learned-signal", "risk", *TRAIN,
                "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 2 and "only used with safety 'both'" in r.stderr


def test_a_point_artifact_carries_no_threshold(fits):
    _, _, point = fits
    assert point.risk_threshold is None and FrozenPredictor.load(point.artifact).risk_threshold is None
    assert np.isfinite(point.summary["model_ade_m"])
