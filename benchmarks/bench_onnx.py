"""The ONNX export's latency beside the torch artifact's, as a risk source calls them.

For E environments (batch 1, 8, 64 and 256 windows) it times, per call, median of many:

- ``risk_all``: every candidate's risk from the per-action head (what ``risk:PATH`` runs once per step
  behind the predictive shield): the torch artifact (eager torch under ``inference_mode``) and its
  ``export-predictor`` file run by onnxruntime;
- ``predict``: the point prediction (``margin:PATH``): the artifact's own path (numba kernels up to 8
  windows, torch above) and onnxruntime.

Both run on one thread (``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``, onnxruntime's intra-op
threads from the same variable), in one process, on the same windows; the export's outputs are checked
equal to the artifact's first. Without ``--artifact`` the model is the default ``fit-rnn`` architecture
(GRU, hidden 64, h = 10, k = 5) with a risk head and a per-action head and random weights (latency does
not depend on the values).

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python benchmarks/bench_onnx.py \\
        [--artifact runs/fit/predictor.safetensors] [--quick] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from bench_predictor import median_ms  # noqa: E402 - the median-of-calls timer the latency benchmarks share

BATCHES = (1, 8, 64, 256)


def default_artifact(out: Path) -> Path:
    """A default-size artifact with both heads and random weights."""
    from safelane.predictor.artifact import save_artifact
    from safelane.predictor.artifact_meta import risk_rule_of
    from safelane.predictor.config import PredictorConfig
    from safelane.predictor.model import StatePredictor
    from safelane.predictor.normalizer import Normalizer
    from safelane.rl.highway.config import HighwayConfig

    rng = np.random.default_rng(0)
    states = (rng.standard_normal((256, 10, 20)) * 20).astype(np.float32)
    torch.manual_seed(0)
    config = PredictorConfig(risk_head=True, per_action_risk=True)
    model = StatePredictor(config, Normalizer.fit(states, states[:, :5]))
    return save_artifact(out, model, {"dataset": "bench@v1", "risk_rule": risk_rule_of(HighwayConfig())})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--artifact",
                        help="a fit-rnn artifact with a per-action head (default: random weights)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from safelane.predictor.artifact import FrozenPredictor
    from safelane.predictor.onnx_export import drawn_windows, export_onnx
    from safelane.predictor.onnx_runtime import OnnxPredictor
    from safelane.shield.query import RiskQuery
    from safelane.shield.sources.artifact import ActionRisk

    repeats = 50 if args.quick else 300
    results: dict = {"machine": platform.processor() or platform.machine(), "threads": 1, "batches": {}}
    with tempfile.TemporaryDirectory() as tmp:
        artifact = Path(args.artifact) if args.artifact else default_artifact(Path(tmp) / "p.safetensors")
        start = time.perf_counter()
        written = export_onnx(artifact, Path(tmp) / "p.onnx")
        results["export_s"] = time.perf_counter() - start
        results["parity"] = written["max_abs_difference"]
        torch_side, onnx_side = FrozenPredictor.load(artifact), OnnxPredictor.load(Path(tmp) / "p.onnx")
        print(f"export {results['export_s']:.1f} s; parity {results['parity']}")
        print(f"{'batch':>6} {'risk_all torch':>15} {'onnx':>8} {'ratio':>6}   {'predict artifact':>17} "
              f"{'onnx':>8} {'ratio':>6}  [ms per call, medians]")
        for batch in BATCHES:
            states, actions = drawn_windows(torch_side, batch, seed=batch)  # around its training mean
            query = RiskQuery(states, actions)
            sources = {"torch": ActionRisk(torch_side, "torch"), "onnx": ActionRisk(onnx_side, "onnx")}
            np.testing.assert_allclose(sources["onnx"].risk_all(query), sources["torch"].risk_all(query),
                                       atol=1e-5)
            row = {f"risk_all_{k}_ms": median_ms(lambda s=s, q=query: s.risk_all(q), repeats)
                   for k, s in sources.items()}
            row |= {f"predict_{k}_ms": median_ms(lambda p=p, s=states, a=actions: p.predict(s, a), repeats)
                    for k, p in (("torch", torch_side), ("onnx", onnx_side))}
            results["batches"][batch] = row
            risk_ratio = row["risk_all_torch_ms"] / row["risk_all_onnx_ms"]
            predict_ratio = row["predict_torch_ms"] / row["predict_onnx_ms"]
            print(f"{batch:>6} {row['risk_all_torch_ms']:>15.3f} {row['risk_all_onnx_ms']:>8.3f} "
                  f"{risk_ratio:>5.1f}x   {row['predict_torch_ms']:>17.3f} {row['predict_onnx_ms']:>8.3f} "
                  f"{predict_ratio:>5.1f}x")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
