"""Helpers of the predictor tests."""

import torch

from safelane.predictor.lightning import PredictorModule


def train_plainly(module: PredictorModule, states, actions, targets, epochs: int, batch: int = 500) -> None:
    """Adam over fixed-order batches of numpy windows, without a Lightning trainer (fast, deterministic)."""
    opt = module.configure_optimizers()
    batches = [tuple(torch.from_numpy(a[i:i + batch]) for a in (states, actions, targets))
               for i in range(0, len(states), batch)]
    for _ in range(epochs):
        for b in batches:
            opt.zero_grad()
            module.loss(*b).backward()
            opt.step()
