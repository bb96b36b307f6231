"""The risk head: calibrated probabilities on data whose violation probability is known, its labels,
and its artifact (round trip, the rule it was trained for)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safelane.predictor.artifact import (
    ArtifactError,
    FrozenPredictor,
    environment_expectations,
    save_artifact,
)
from safelane.predictor.config import PredictorConfig
from safelane.predictor.lightning import PredictorModule, violation_labels
from safelane.predictor.metrics import probability_scores
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import static_violation

from .conftest import train_plainly

CFG = HighwayConfig()
RULE = (CFG.rule.front_time_s, CFG.rule.front_gap_m)


def known_risk_windows(n: int, seed: int):
    """Windows whose front gap collapses at step 1 with probability ``sigmoid((v - 25) / 1.5)``.

    The ego speed ``v`` is in the history; nothing else tells the outcomes apart, so a calibrated
    head must output that probability.
    """
    rng = np.random.default_rng(seed)
    v = rng.uniform(18.0, 32.0, n)
    p = 1.0 / (1.0 + np.exp(-(v - 25.0) / 1.5))
    base = np.r_[1.8, 0.0, [120.0, 0.0, 0.0], [50.0, 0.0, 0.0], [120.0, 0.0, 0.0] * 4].astype(np.float32)
    states = np.tile(base, (n, 2, 1))
    states[:, :, 1] = v[:, None]
    targets = states[:, -1:].copy()
    hit = rng.random(n) < p
    targets[hit, 0, 5] = 5.0                                     # the front gap falls to 5 m: a violation
    return states, np.zeros((n, 2), np.int64), targets, p


def test_labels_are_the_static_rule_on_the_true_future():
    states, _, targets, _ = known_risk_windows(500, 1)
    labels = violation_labels(torch.from_numpy(targets), CFG.sensing_range_m, *RULE).numpy()
    truth = static_violation(targets, CFG)
    np.testing.assert_array_equal(labels[:, 0], truth[:, 0])
    np.testing.assert_array_equal(labels[:, 1], truth.any(axis=1))


def test_a_risk_head_learns_a_known_probability_calibrated():
    states, actions, targets, _ = known_risk_windows(12_000, 2)
    torch.manual_seed(0)
    model = StatePredictor(PredictorConfig(hidden=16, history=2, horizon=1, risk_head=True),
                           Normalizer.fit(states, targets))
    train_plainly(PredictorModule(model, lr=1e-2, risk_rule=RULE), states, actions, targets, epochs=12)
    test_states, test_actions, test_targets, p_true = known_risk_windows(4_000, 3)
    with torch.no_grad():
        risk = model.risk_probabilities(torch.from_numpy(test_states), torch.from_numpy(test_actions)).numpy()
    assert np.abs(risk[:, -1] - p_true).mean() < 0.05          # it learned the probability itself
    scores = probability_scores(static_violation(test_targets, CFG).any(axis=1), risk[:, -1])
    assert scores["ece"] < 0.03
    np.testing.assert_allclose(risk[:, 0], risk[:, 1], atol=0.05)  # k = 1: at step 1 is within k


def test_a_risk_head_travels_in_the_artifact_with_its_rule(tmp_path):
    states, actions, targets, _ = known_risk_windows(64, 4)
    torch.manual_seed(0)
    model = StatePredictor(PredictorConfig(hidden=8, history=2, horizon=1, risk_head=True),
                           Normalizer.fit(states, targets))
    rule = {"front_time_s": RULE[0], "front_gap_m": RULE[1]}
    path = save_artifact(tmp_path / "p.safetensors", model, {"risk_rule": rule})
    frozen = FrozenPredictor.load(path, expect=environment_expectations(CFG))
    with torch.no_grad():
        want = model.risk_probabilities(torch.from_numpy(states), torch.from_numpy(actions)).numpy()
    np.testing.assert_array_equal(frozen.predict_risk(states, actions), want)
    other = HighwayConfig.from_dict({"rule": {"front_time_s": 2.0}})
    with pytest.raises(ArtifactError, match="risk_rule"):
        frozen.require(environment_expectations(other))
    bare = save_artifact(tmp_path / "q.safetensors", model, {})
    with pytest.raises(ArtifactError, match="risk_rule"):
        FrozenPredictor.load(bare)


def test_a_predictor_without_a_risk_head_says_so(tmp_path):
    states, actions, targets, _ = known_risk_windows(64, 5)
    model = StatePredictor(PredictorConfig(hidden=8, history=2, horizon=1), Normalizer.fit(states, targets))
    frozen = FrozenPredictor.load(save_artifact(tmp_path / "p.safetensors", model, {}),
                                  expect=environment_expectations(HighwayConfig.from_dict(
                                      {"rule": {"front_time_s": 2.0}})))  # no risk head: the rule is moot
    assert not frozen.has_risk_head
    with pytest.raises(ArtifactError, match="no risk head"):
        frozen.predict_risk(states, actions)


@pytest.mark.parametrize("threshold", [{"precision_target": 0.8, "threshold": 1.5},
                                       {"precision_target": 0.0, "threshold": 0.5},
                                       {"threshold": 0.5}, "0.5"])
def test_a_tampered_risk_threshold_is_refused(tmp_path, threshold):
    states, actions, targets, _ = known_risk_windows(64, 6)
    model = StatePredictor(PredictorConfig(hidden=8, history=2, horizon=1, risk_head=True),
                           Normalizer.fit(states, targets))
    rule = {"front_time_s": RULE[0], "front_gap_m": RULE[1]}
    with pytest.raises(ArtifactError, match="risk_threshold"):
        FrozenPredictor.load(save_artifact(tmp_path / "p.safetensors", model,
                                           {"risk_rule": rule, "risk_threshold": threshold}))
    fine = {"risk_rule": rule, "risk_threshold": {"precision_target": 0.8, "threshold": None}}
    assert FrozenPredictor.load(save_artifact(tmp_path / "q.safetensors", model, fine)).risk_threshold \
        == fine["risk_threshold"]
    point = StatePredictor(PredictorConfig(hidden=8, history=2, horizon=1), Normalizer.fit(states, targets))
    with pytest.raises(ArtifactError, match="risk_threshold"):
        FrozenPredictor.load(save_artifact(tmp_path / "r.safetensors", point,
                                           {"risk_threshold": fine["risk_threshold"]}))
