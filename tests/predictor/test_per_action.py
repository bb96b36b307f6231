"""The per-action risk head (``fit-rnn --per-action-risk``): one forward pass scores every candidate, its
labels (counterfactual where the version has them, the executed outcome elsewhere), the recorded τ and
``risk:PATH@recorded``, and the open-loop metrics a shield is judged by (counterfactual AUPRC, regret)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from safelane.core.errors import ConfigError
from safelane.datasets.store import DatasetStore
from safelane.predictor.artifact import FrozenPredictor
from safelane.predictor.config import PredictorConfig
from safelane.predictor.lightning import PredictorModule
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.shield.build import threshold_of
from safelane.shield.predictive import PredictiveShield
from safelane.shield.query import RiskQuery
from safelane.shield.scoring import counterfactual_auprc, shield_choice, shield_regret
from safelane.shield.sources.artifact import ActionRisk
from safelane.shield.specs import parse_shield
from safelane.training.runtime.configs import CollectConfig, FitConfig
from safelane.training.stages.collection import collect
from safelane.training.stages.fitting import fit_rnn

from ..rl.agent.test_oracle import CFG


def model(seed: int = 0) -> StatePredictor:
    torch.manual_seed(seed)
    stats = Normalizer(np.zeros(20, np.float32), np.ones(20, np.float32), np.ones((3, 20), np.float32))
    return StatePredictor(PredictorConfig(hidden=16, history=4, horizon=3, per_action_risk=True), stats)


def windows(n: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(20, 10, (n, 4, 20)).astype(np.float32), rng.integers(0, 8, (n, 4))


def test_one_forward_scores_every_candidate_and_equals_scoring_them_one_at_a_time():
    frozen = FrozenPredictor(model(), {"history": 4, "horizon": 3})
    states, actions = windows()
    source = ActionRisk(frozen, "risk:x")
    query = RiskQuery(states, actions)
    every = source.risk_all(query)
    assert every.shape == (6, 8) and ((every > 0) & (every < 1)).all()
    for a in range(8):
        np.testing.assert_allclose(source.risk(query, np.full((6, 1), a))[:, 0], every[:, a], rtol=1e-6)
    other = actions.copy()
    other[:, -1] = (other[:, -1] + 3) % 8  # the candidate's place is not looked at
    np.testing.assert_array_equal(source.risk_all(RiskQuery(states, other)), every)


class Counting:
    def __init__(self, frozen):
        self.frozen, self.calls = frozen, 0
        self.metadata = frozen.metadata

    def predict_action_risk(self, states, actions):
        self.calls += 1
        return self.frozen.predict_action_risk(states, actions)


def test_the_shield_runs_one_forward_pass_per_step_whatever_it_flags():
    counting = Counting(FrozenPredictor(model(), {"history": 4, "horizon": 3}))
    source = ActionRisk(counting, "risk:x")
    shield = PredictiveShield(source, 0.0, 6, HandcraftedSafety(CFG, 0.0))  # τ = 0: every step flagged
    states, _ = windows()
    for step in range(3):
        shield.pre_action(states[:, step], np.zeros(6, np.int64))
        assert counting.calls == step + 1


def test_windows_with_counterfactual_labels_train_every_candidate_and_the_others_the_executed_one():
    m = model()
    module = PredictorModule(m, risk_rule=(CFG.rule.front_time_s, CFG.rule.front_gap_m))
    states, actions = (torch.from_numpy(x) for x in windows(2))
    targets = torch.full((2, 3, 20), 200.0)
    labels = torch.tensor([[0.5] * 8, [float("nan")] * 8])
    logits = m.action_risk_logits(states, actions)
    executed = logits[1, actions[1, -1]]
    want = torch.nn.functional.binary_cross_entropy_with_logits(
        torch.cat([logits[0], executed[None]]), torch.cat([labels[0], torch.zeros(1)]))
    got = module._action_risk_loss(states, actions, targets, labels)
    torch.testing.assert_close(got, want)


def test_regret_and_counterfactual_auprc_on_hand_built_steps():
    oracle = np.array([[0.9, 0.1, 0.0, 0.5], [0.0, 0.0, 0.0, 0.0]])
    allowed = np.array([[True, True, False, True], [True] * 4])
    perfect = oracle.copy()
    backwards = 1.0 - oracle
    executed = np.array([0, 1])
    # a 0.9 label is a tenth negative, so the best ranking scores below 1; the reversed one far below it
    best = counterfactual_auprc(perfect, oracle, allowed)
    assert best == pytest.approx(0.6 * 0.9 + (0.5 / 1.5) * 0.7 + (0.1 / 1.5) * 0.5)
    assert counterfactual_auprc(backwards, oracle, allowed) < 0.5 < best
    # the Bayes-optimal shield: action 1 (0.1) where 0 is flagged, the disallowed 2 never chosen
    assert shield_choice(perfect, allowed, executed, 0.3).tolist() == [1, 1]
    np.testing.assert_allclose(shield_regret(perfect, oracle, allowed, executed, 0.3), [0.0, 0.0])
    np.testing.assert_allclose(shield_regret(backwards, oracle, allowed, executed, 0.3), [0.8, 0.0])


@pytest.fixture(scope="module")
def fits(tmp_path_factory):
    root = tmp_path_factory.mktemp("per_action")
    store = DatasetStore(root / "store")
    rule = {"episodes": 12, "policy": "rule", "num_envs": 4}
    collect(CollectConfig("plain", **rule), store, progress=False)
    collect(CollectConfig("cf", **rule, counterfactual="oracle:2"), store, progress=False)
    out = {}
    for name in ("plain", "cf"):
        fit_rnn(FitConfig(name, hidden=16, history=4, horizon=5, max_epochs=1, per_action_risk=True,
                          risk_precision=0.05), store, root / name, progress=False)
        out[name] = FrozenPredictor.load(root / name / "predictor.safetensors")
    return out


def test_a_version_without_labels_trains_on_executed_outcomes_and_one_with_them_on_its_labels(fits):
    assert fits["plain"].action_risk_labels == "executed"
    assert fits["cf"].action_risk_labels == "counterfactual"
    record = fits["cf"].metadata["per_action"]
    assert record["labelled_train_windows"] == record["train_windows"] > 0
    assert "counterfactual_auprc" in record["test"] and record["counterfactual"]["samples"] == 2
    report = json.loads((fits["cf"].path.parent / "report.json").read_text())
    assert report["candidates"]["head"] == "per-action" and report["candidates"]["labelled_windows"] > 0
    assert 0 <= report["summary"]["candidates_counterfactual_auprc"] <= 1
    written = (fits["cf"].path.parent / "report.md").read_text()
    assert "Candidates (per-action): executed-action AUPRC" in written


def test_recorded_uses_the_artifacts_threshold_and_is_refused_without_one(fits):
    spec = parse_shield("handcrafted+risk:x@recorded")
    assert spec.recorded and spec.label == "handcrafted+risk:x@recorded"
    source = ActionRisk(fits["cf"], "risk:x")
    recorded = fits["cf"].metadata["per_action"]["threshold_record"]["threshold"]
    if recorded is not None:
        assert threshold_of(spec, source) == recorded
    source.predictor = FrozenPredictor(fits["cf"].model, {"history": 5, "horizon": 5, "per_action": {
        "labels": "counterfactual", "threshold_record": {"precision_target": 0.8, "threshold": None}}})
    with pytest.raises(ConfigError, match="records no threshold"):
        threshold_of(spec, source)
    with pytest.raises(ConfigError, match="needs a risk:PATH source"):
        parse_shield("handcrafted+cv@recorded")
