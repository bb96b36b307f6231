"""The compiled small-batch kernels compute what the torch model computes."""

import numpy as np
import pytest
import torch

from safelane.predictor.artifact import COMPILED_MAX_BATCH, FrozenPredictor
from safelane.predictor.config import PredictorConfig
from safelane.predictor.fast import CompiledPredictor
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer


@pytest.mark.parametrize("cell, layers", [("gru", 1), ("lstm", 1), ("gru", 2), ("lstm", 2)])
def test_compiled_forward_matches_torch(cell, layers):
    rng = np.random.default_rng(1)
    states = (rng.standard_normal((12, 6, 20)) * 20).astype(np.float32)
    states[:, :, 5] = np.where(rng.random((12, 6)) < 0.3, 120.0, states[:, :, 5])  # some empty FC slots
    actions = rng.integers(0, 8, (12, 6))
    torch.manual_seed(0)
    model = StatePredictor(PredictorConfig(cell=cell, hidden=16, layers=layers, history=6, horizon=3),
                           Normalizer.fit(states, states[:, :3], dt_s=0.5), dt_s=0.5).eval()
    with torch.no_grad():
        ref = model(torch.from_numpy(states), torch.from_numpy(actions)).numpy()
    got = CompiledPredictor(model).predict(states, actions)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)


def test_predict_uses_either_path_with_the_same_answer():
    rng = np.random.default_rng(2)
    states = (rng.standard_normal((COMPILED_MAX_BATCH + 4, 10, 20)) * 20).astype(np.float32)
    actions = rng.integers(0, 8, states.shape[:2])
    model = StatePredictor(PredictorConfig(hidden=8), Normalizer.fit(states, states[:, :5]))
    frozen = FrozenPredictor(model, {})
    big = frozen.predict(states, actions)                               # torch
    small = frozen.predict(states[:COMPILED_MAX_BATCH], actions[:COMPILED_MAX_BATCH])  # compiled
    np.testing.assert_allclose(small, big[:COMPILED_MAX_BATCH], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("cell", ["gru", "lstm"])
def test_the_compiled_risk_head_matches_torch(cell):
    rng = np.random.default_rng(3)
    states = (rng.standard_normal((COMPILED_MAX_BATCH + 3, 6, 20)) * 20).astype(np.float32)
    actions = rng.integers(0, 8, states.shape[:2])
    torch.manual_seed(0)
    model = StatePredictor(PredictorConfig(cell=cell, hidden=16, history=6, horizon=3, risk_head=True),
                           Normalizer.fit(states, states[:, :3])).eval()
    frozen = FrozenPredictor(model, {})
    big = frozen.predict_risk(states, actions)                          # torch
    small = frozen.predict_risk(states[:2], actions[:2])                # compiled
    with torch.no_grad():
        ref = model.risk_probabilities(torch.from_numpy(states), torch.from_numpy(actions)).numpy()
    np.testing.assert_allclose(big, ref, rtol=1e-6)
    np.testing.assert_allclose(small, ref[:2], rtol=1e-4, atol=1e-5)
    pred_big, risk_big = frozen.predict_with_risk(states, actions)   # one encoding for both heads
    pred_small, risk_small = frozen.predict_with_risk(states[:2], actions[:2])
    np.testing.assert_array_equal(risk_big, big)
    np.testing.assert_array_equal(pred_big, frozen.predict(states, actions))
    np.testing.assert_array_equal(risk_small, small)
    np.testing.assert_array_equal(pred_small, frozen.predict(states[:2], actions[:2]))
