"""The Lightning wrapper: masked loss, fast_dev_run and a short fit that learns."""

import lightning as L
import numpy as np
import torch

from safelane.datasets.windows import SequenceWindows
from safelane.predictor.config import PredictorConfig
from safelane.predictor.lightning import PredictorModule, WindowDataModule, comparable
from safelane.predictor.metrics import comparable_mask
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer
from safelane.rl.agent.rollout import record_episodes
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import RulePolicy


def windows_from_rollouts(episodes=12):
    cfg = HighwayConfig()
    eps = record_episodes(RulePolicy(cfg), episodes, cfg, num_envs=episodes, seed=0)
    ep = np.concatenate([np.full(len(e.reward), i) for i, e in enumerate(eps)])
    cat = lambda f: np.concatenate([getattr(e, f) for e in eps])  # noqa: E731
    return SequenceWindows.build(ep, cat("state").astype(np.float32), cat("next_state").astype(np.float32),
                                 cat("action"), history=10, horizon=5)


def setup(hidden=16, episodes=12):
    w = windows_from_rollouts(episodes)
    split = w.split(seed=0)
    train = w.get(split[0])
    model = StatePredictor(PredictorConfig(hidden=hidden), Normalizer.fit(train.states, train.targets))
    return w, split, model


def test_torch_mask_matches_numpy_mask():
    w, split, model = setup()
    b = w.get(split[0][:200])
    ref = comparable_mask(b.states[:, -1], b.targets, 120.0)
    got = comparable(torch.from_numpy(b.states[:, -1:]), torch.from_numpy(b.targets), model.dx_index, 120.0)
    np.testing.assert_array_equal(got.numpy().astype(bool), ref)


def test_fast_dev_run_and_a_short_fit_beats_the_physics_start():
    torch.manual_seed(0)
    w, split, model = setup(episodes=48)
    data = WindowDataModule(w, split, batch_size=256)
    module = PredictorModule(model, lr=3e-3)
    L.Trainer(fast_dev_run=True, accelerator="cpu", logger=False, enable_progress_bar=False,
              enable_model_summary=False).fit(module, datamodule=data)
    val = data.val_dataloader()

    def val_loss():
        with torch.no_grad():
            return np.mean([module.loss(*b).item() for b in val])

    trained_head = {k: v.clone() for k, v in model.head.state_dict().items()}
    with torch.no_grad():  # a zero head is exactly the constant-velocity baseline
        model.head.weight.zero_()
        model.head.bias.zero_()
    physics = val_loss()
    model.head.load_state_dict(trained_head)
    L.Trainer(max_epochs=12, accelerator="cpu", logger=False, enable_checkpointing=False,
              enable_progress_bar=False, enable_model_summary=False).fit(module, datamodule=data)
    after = val_loss()
    assert np.isfinite(after) and after < 0.95 * physics, (after, physics)
