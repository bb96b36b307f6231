"""K trajectories: the metrics against their definitions, a bimodal future learned by winner-takes-all,
the compiled path and the artifact."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safelane.predictor.artifact import ArtifactError, FrozenPredictor, save_artifact
from safelane.predictor.config import PredictorConfig
from safelane.predictor.features import DX_COLUMNS
from safelane.predictor.lightning import PredictorModule
from safelane.predictor.model import StatePredictor
from safelane.predictor.modes_report import mode_metrics
from safelane.predictor.normalizer import Normalizer
from safelane.rl.highway.config import HighwayConfig

from .conftest import train_plainly

CFG = HighwayConfig()


def bimodal_windows(n: int, seed: int):
    """The front gap (50 m) opens or closes by 8 m at step 1 with probability 1/2 each: nothing in
    the history tells which, so one trajectory must hedge and two can each be right."""
    rng = np.random.default_rng(seed)
    base = np.r_[1.8, 25.0, [120.0, 0.0, 0.0], [50.0, 0.0, 0.0], [120.0, 0.0, 0.0] * 4].astype(np.float32)
    states = np.tile(base, (n, 2, 1))
    targets = states[:, -1:].copy()
    targets[:, 0, 5] += np.where(rng.random(n) < 0.5, 8.0, -8.0)
    return states, np.zeros((n, 2), np.int64), targets


def fit(modes: int, states, actions, targets) -> StatePredictor:
    torch.manual_seed(0)
    model = StatePredictor(PredictorConfig(hidden=16, history=2, horizon=1, modes=modes),
                           Normalizer.fit(states, targets))
    train_plainly(PredictorModule(model, lr=1e-2), states, actions, targets, epochs=15)
    return model.eval()


def test_two_trajectories_find_both_futures_that_one_must_average():
    train = bimodal_windows(6_000, 0)
    states, actions, targets = bimodal_windows(2_000, 1)
    one, two = FrozenPredictor(fit(1, *train), {}), FrozenPredictor(fit(2, *train), {})
    single = mode_metrics(one.predict(states, actions)[:, None], np.ones((len(states), 1)), states[:, -1],
                          targets, CFG)
    trajectories, probs, scales = two.predict_modes(states, actions)
    multi = mode_metrics(trajectories, probs, states[:, -1], targets, CFG, scales)
    assert single["min_fde_m"] > 5.0 / 6          # ~8 m off on the one slot that moved, of six
    assert multi["min_fde_m"] < 0.25 * single["min_fde_m"]
    assert np.abs(probs - 0.5).max() < 0.15 and multi["miss_rate"] < 0.05 < single["miss_rate"]
    front = np.sort(trajectories[0, :, 0, DX_COLUMNS[1]])
    np.testing.assert_allclose(front, [42.0, 58.0], atol=1.0)
    assert np.isfinite(multi["nll_per_step"]).all()


def test_mode_metrics_follow_their_definitions():
    rng = np.random.default_rng(5)
    n, K, k = 40, 3, 4
    last = np.full((n, 20), 200.0)
    last[:, list(DX_COLUMNS)] = rng.uniform(-60, 60, (n, 6))
    last[:5, list(DX_COLUMNS)] = 200.0                              # windows with no comparable slot
    targets = np.repeat(last[:, None], k, axis=1) + rng.normal(0, 1, (n, k, 20))
    targets[:5] = 200.0
    traj = targets[:, None] + rng.normal(0, 2, (n, K, k, 20))
    probs = rng.dirichlet(np.ones(K), n)
    scales = rng.uniform(0.5, 2.0, (n, K, k, 6))
    got = mode_metrics(traj, probs, last, targets, CFG, scales)
    cols = list(DX_COLUMNS)
    ade, fde, brier, miss, nll = [], [], [], [], np.zeros(k)
    for i in range(5, n):
        e = np.abs(traj[i][..., cols] - targets[i][None][..., cols])    # (K, k, 6), every slot comparable
        ade.append(e.mean(axis=(1, 2)).min())
        f = e[:, -1].mean(axis=1)
        fde.append(f.min())
        brier.append(f.min() + (1 - probs[i, f.argmin()]) ** 2)
        miss.append(e[:, -1].max(axis=1).min() > 2.0)
        dens = (probs[i][:, None, None] * np.exp(-e / scales[i]) / (2 * scales[i])).sum(axis=0)   # (k, 6)
        nll += -np.log(dens).mean(axis=1)
    assert got["min_ade_m"] == pytest.approx(np.mean(ade)) and got["min_fde_m"] == pytest.approx(np.mean(fde))
    assert got["brier_min_fde_m"] == pytest.approx(np.mean(brier))
    assert got["miss_rate"] == pytest.approx(np.sum(miss) / n)      # windows without a slot never miss
    np.testing.assert_allclose(got["nll_per_step"], nll / (n - 5), rtol=1e-9)


def test_the_compiled_path_predicts_the_most_probable_trajectory(tmp_path):
    rng = np.random.default_rng(2)
    states = (rng.standard_normal((12, 4, 20)) * 20).astype(np.float32)
    actions = rng.integers(0, 8, states.shape[:2])
    torch.manual_seed(1)
    model = StatePredictor(PredictorConfig(hidden=8, history=4, horizon=3, modes=4),
                           Normalizer.fit(states, states[:, :3]))
    frozen = FrozenPredictor.load(save_artifact(tmp_path / "p.safetensors", model, {}))
    assert frozen.modes == 4 and frozen.metadata["modes"] == 4
    trajectories, probs, _ = frozen.predict_modes(states, actions)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, rtol=1e-6)
    top = trajectories[np.arange(len(states)), probs.argmax(axis=1)]
    np.testing.assert_allclose(frozen.predict(states, actions), top, rtol=1e-6)        # torch
    np.testing.assert_allclose(frozen.predict(states[:3], actions[:3]), top[:3], rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("modes", ["2", 0, 99, True])
def test_a_tampered_mode_count_is_refused(tmp_path, modes):
    states = np.zeros((4, 2, 20), np.float32)
    model = StatePredictor(PredictorConfig(hidden=8, history=2, horizon=1, modes=2),
                           Normalizer.fit(states, states[:, :1]))
    with pytest.raises(ArtifactError, match="modes"):
        FrozenPredictor.load(save_artifact(tmp_path / "p.safetensors", model, {"modes": modes}))


def test_a_single_mode_predictor_has_no_modes_to_give(tmp_path):
    states = np.zeros((4, 2, 20), np.float32)
    model = StatePredictor(PredictorConfig(hidden=8, history=2, horizon=1),
                           Normalizer.fit(states, states[:, :1]))
    frozen = FrozenPredictor(model, {})
    with pytest.raises(ArtifactError, match="one trajectory"):
        frozen.predict_modes(states, np.zeros((4, 2), np.int64))
