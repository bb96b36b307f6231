"""Predictor model shapes, presence handling and the physics baselines."""

import numpy as np
import pytest
import torch

from safelane.core.errors import ConfigError
from safelane.datasets.windows import SequenceWindows
from safelane.predictor.baselines import constant_velocity, persistence
from safelane.predictor.config import PredictorConfig
from safelane.predictor.features import feature_mask, presence
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer


def constant_velocity_episode(T=30, dt=1.0):
    """Ego at 27 m/s; a car ahead closing at 2 m/s and one behind, both at constant speed."""
    t = np.arange(T + 1, dtype=np.float32)
    states = np.tile(np.r_[3.6, 27.0, [120.0, 5.0, 3.6, 0, 0, 0, 120.0, 5.0, -3.6,
                                       -120.0, -5.0, 3.6, 0, 0, 0, -120.0, -5.0, -3.6]], (T + 1, 1))
    states[:, 5], states[:, 6], states[:, 7] = 80.0 - 2.0 * t * dt, -2.0, 0.0        # FC
    states[:, 14], states[:, 15], states[:, 16] = -60.0 + 1.0 * t * dt, 1.0, 0.0     # RC
    return states.astype(np.float32)


def test_constant_velocity_baseline_is_exact_on_constant_velocity_data():
    s = constant_velocity_episode()
    w = SequenceWindows.build(np.zeros(30, np.int64), s[:-1], s[1:], np.zeros(30, np.int64), 10, 5)
    batch = w.get(np.arange(len(w)))
    pred = constant_velocity(batch.states, 5, dt_s=1.0)
    np.testing.assert_allclose(pred, batch.targets, atol=1e-5)
    assert np.abs(persistence(batch.states, 5) - batch.targets).max() > 1.0


def test_presence_and_masks_follow_the_sentinels():
    s = constant_velocity_episode()[0]
    assert presence(s).tolist() == [False, True, False, False, True, False]
    mask = feature_mask(s)
    assert mask[:2].all() and mask[5:8].all() and not mask[2:5].any()


@pytest.mark.parametrize("cell", ["gru", "lstm"])
def test_model_shapes_and_residual_on_constant_velocity(cell):
    cfg = PredictorConfig(cell=cell, hidden=16, history=10, horizon=5)
    rng = np.random.default_rng(0)
    states = rng.standard_normal((7, 10, 20)).astype(np.float32)
    targets = rng.standard_normal((7, 5, 20)).astype(np.float32)
    model = StatePredictor(cfg, Normalizer.fit(states, targets))
    x, a = torch.from_numpy(states), torch.from_numpy(rng.integers(0, 8, (7, 10)))
    assert model.features(x, a).shape == (7, 10, 20 + 6 + 8)
    out = model(x, a)
    assert out.shape == (7, 5, 20)
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.zero_()
        zero_head = model(x, a).numpy()
    np.testing.assert_allclose(zero_head, constant_velocity(states, 5, dt_s=1.0), atol=1e-5)
    assert model.delta_std.shape == (5, 20)  # one scale per horizon step and feature


def test_config_validation():
    with pytest.raises(ConfigError):
        PredictorConfig(cell="rnn")
    with pytest.raises(ConfigError):
        PredictorConfig(horizon=0)
