"""Where a `fit-rnn` training step goes, and how far it is from its arithmetic.

    python benchmarks/profile_fit.py --store runs/repro-quick/store [--dataset rollouts]
        [--threads 1 2] [--steps 60] [--json out.json]

On a version's windows (h = 10, k = 5, batches of 512, a GRU of 64: the defaults), per thread count:
the loss's forward, its backward and Adam's step, each in milliseconds per batch (the same batches
``fit-rnn`` trains on, timed outside Lightning); the GRU alone (forward + backward for the weights);
the measured rate of one recurrent matrix product (512 x 64 by 64 x 192, torch's BLAS); and the
floor: the GRU's multiply-adds at that rate. Lightning's own cost per step is ``fit_seconds`` of a
real fit divided by its steps, less these parts (see RESULTS.md).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
from bench_predictor import median_ms  # benchmarks/ is on sys.path when this runs as a script

from safelane.core.provenance import cpu_model
from safelane.datasets.store import DatasetStore
from safelane.predictor.data import load_windows
from safelane.predictor.features import INPUT_DIM
from safelane.predictor.lightning import PredictorModule, WindowBatches
from safelane.predictor.model import PredictorConfig, StatePredictor
from safelane.predictor.normalizer import Normalizer

BATCH, HISTORY, HORIZON, HIDDEN = 512, 10, 5, 64


def gru_flops(batch: int = BATCH, steps: int = HISTORY, inputs: int = INPUT_DIM,
              hidden: int = HIDDEN) -> float:
    """Floating-point operations of one GRU forward and backward (weights' gradients, not the input's).

    Forward: the input projection of every step and one recurrent product per step; backward: the
    recurrent products' input and weight gradients per step and the input weights' gradient.
    """
    gates = 3 * hidden
    projection = 2 * batch * steps * inputs * gates
    recurrent = 2 * batch * hidden * gates * steps
    return projection + recurrent + 2 * recurrent + projection


def profile(store: str, dataset: str, steps: int) -> dict[str, float]:
    """Milliseconds per batch of each part, the GEMM rate and the floor, at torch's current threads."""
    torch.manual_seed(0)
    st = DatasetStore(store)
    data = load_windows(st, st.resolve(dataset), HISTORY, HORIZON)
    index = np.arange(len(data.windows))
    sample = data.windows.get(index[:20000])
    stats = Normalizer.fit(sample.states, sample.targets, data.highway.dt_s, data.highway.sensing_range_m)
    model = StatePredictor(PredictorConfig(), stats, data.highway.sensing_range_m, data.highway.dt_s)
    module = PredictorModule(model, lr=2e-3)
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-3)
    batches = list(WindowBatches(data.windows, index, BATCH, True, 0))[:steps]
    parts = {"forward_ms": [], "backward_ms": [], "adam_ms": []}
    for i in range(len(batches) + 5):
        batch = batches[i % len(batches)]
        t0 = time.perf_counter()
        loss = module.loss(*batch)
        t1 = time.perf_counter()
        optimizer.zero_grad()
        loss.backward()
        t2 = time.perf_counter()
        optimizer.step()
        t3 = time.perf_counter()
        if i >= 5:
            for name, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2), strict=True):
                parts[name].append(dt * 1e3)
    out = {name: statistics.median(v) for name, v in parts.items()}
    gru, x = model.encoder, model.features(*batches[0][:2]).detach()

    def gru_step():
        encoded, _ = gru(x)
        gru.zero_grad()
        encoded[:, -1].square().sum().backward()

    out["gru_alone_ms"] = median_ms(gru_step, steps)
    a, b = torch.randn(BATCH, HIDDEN), torch.randn(HIDDEN, 3 * HIDDEN)
    product_ms = median_ms(lambda: a @ b, 500)
    out["gemm_gflops"] = 2 * BATCH * HIDDEN * 3 * HIDDEN / (product_ms * 1e-3) / 1e9
    out["gru_floor_ms"] = gru_flops() / (out["gemm_gflops"] * 1e9) * 1e3
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--store", required=True)
    parser.add_argument("--dataset", default="rollouts")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        rows[threads] = profile(args.store, args.dataset, args.steps)
        print(f"{threads} thread(s): " + ", ".join(f"{k} {v:.2f}" for k, v in rows[threads].items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cpu": cpu_model(), "torch": torch.__version__, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
