"""Step-1 gap error of a predictor against constant velocity, with an episode-bootstrap interval.

The question of issue 13: is the model's step-1 gap displacement error strictly below constant
velocity's? Windows of one episode are not independent, so the interval resamples whole episodes
(the test split's), and the statistic is the difference of the two pooled mean |dx error| over
comparable slots (the report's per-step displacement at j = 1).

    .venv/bin/python benchmarks/experiments/bench_step1_gap.py \\
        --predictor runs/paper-a/predictor/predictor.safetensors \\
        --store runs/paper-a/store --dataset rollouts-oracle@v1
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from safelane.datasets.store import DatasetStore
from safelane.predictor.artifact import FrozenPredictor
from safelane.predictor.baselines import constant_velocity
from safelane.predictor.data import load_windows
from safelane.predictor.features import DX_COLUMNS
from safelane.predictor.metrics import comparable_mask
from safelane.predictor.scoring import predict_all


def step1_errors(pred: np.ndarray, targets: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-window sum of |dx error| over comparable slots at step 1 ``(n,)``."""
    cols = list(DX_COLUMNS)
    err = np.abs(pred[:, 0, cols].astype(np.float64) - targets[:, 0, cols])
    return np.where(mask[:, 0, cols], err, 0.0).sum(axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--predictor", required=True)
    parser.add_argument("--store", required=True)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--boot", type=int, default=10_000)
    args = parser.parse_args()
    predictor = FrozenPredictor.load(args.predictor)
    meta = predictor.metadata
    data = load_windows(DatasetStore(args.store), args.dataset, meta["history"], meta["horizon"])
    test = data.windows.split(tuple(meta["split"]), seed=meta["split_seed"])[2]
    batch = data.windows.get(test)
    mask = comparable_mask(batch.states[:, -1], batch.targets, data.highway.sensing_range_m)
    model = step1_errors(predict_all(predictor, batch.states, batch.actions), batch.targets, mask)
    cv = step1_errors(constant_velocity(batch.states, batch.targets.shape[1], data.highway.dt_s,
                                        data.highway.sensing_range_m), batch.targets, mask)
    count = mask[:, 0, list(DX_COLUMNS)].sum(axis=1)
    episodes, which = np.unique(data.windows.window_episode[test], return_inverse=True)
    per_ep = np.stack([np.bincount(which, w, len(episodes)) for w in (model, cv, count)], axis=1)
    rng = np.random.default_rng(0)
    draws = per_ep[rng.integers(0, len(episodes), (args.boot, len(episodes)))].sum(axis=1)
    diffs = (draws[:, 0] - draws[:, 1]) / draws[:, 2]
    total = per_ep.sum(axis=0)
    lo, hi = np.quantile(diffs, [0.025, 0.975])
    print(json.dumps({"windows": int(len(test)), "episodes": int(len(episodes)),
                      "model_step1_m": total[0] / total[2], "cv_step1_m": total[1] / total[2],
                      "difference_m": (total[0] - total[1]) / total[2], "ci95_m": [lo, hi],
                      "verdict": "model lower" if hi < 0 else "cv lower" if lo > 0 else "tie"}, indent=1))


if __name__ == "__main__":
    main()
