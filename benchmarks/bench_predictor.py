"""Predictor inference latency (the safe agent's inner loop) and the lookahead's training overhead.

1. ``FrozenPredictor.predict`` at batch 1, 64 and 1,024 (default model: GRU and LSTM, hidden 64,
   h = 10, k = 5), next to each backend alone (compiled numba kernels, eager torch) and torch on one
   thread, and ``predict_with_risk`` of a model with a risk head (what the risk-aware learned module
   calls); medians of many calls.
2. The arithmetic floor at batch 1,024: the model's multiply-adds divided by the rate of the same
   matrix products in torch on this machine.
3. Training throughput of ``both`` relative to ``handcrafted`` (one agent, each case in its own
   process so numba and torch threads do not meet in one).

    python benchmarks/bench_predictor.py [--quick] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from safelane.predictor.artifact import FrozenPredictor, save_artifact
from safelane.predictor.config import PredictorConfig
from safelane.predictor.features import INPUT_DIM
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer

BATCHES = (1, 64, 1024)


def make_predictor(cell: str, risk_head: bool = False) -> FrozenPredictor:
    """A default-size predictor with random weights (latency does not depend on the values)."""
    rng = np.random.default_rng(0)
    states = (rng.standard_normal((256, 10, 20)) * 20).astype(np.float32)
    torch.manual_seed(0)
    model = StatePredictor(PredictorConfig(cell=cell, risk_head=risk_head),
                           Normalizer.fit(states, states[:, :5]))
    return FrozenPredictor(model, {"history": 10, "horizon": 5})


def median_ms(fn, repeats: int) -> float:
    for _ in range(max(3, repeats // 10)):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def latency(cell: str, quick: bool) -> dict[str, dict[int, float]]:
    """Milliseconds per call for each backend and batch size."""
    fp, risky = make_predictor(cell), make_predictor(cell, risk_head=True)
    rng = np.random.default_rng(1)
    out: dict[str, dict[int, float]] = {"auto (2 threads)": {}, "compiled": {}, "torch 2 threads": {},
                                        "torch 1 thread": {}}

    def torch_call(s, a):
        with torch.inference_mode():
            fp.model(torch.from_numpy(s), torch.from_numpy(a))

    for b in BATCHES:
        s = (rng.standard_normal((b, 10, 20)) * 20).astype(np.float32)
        a = rng.integers(0, 8, (b, 10))
        reps = (50 if quick else 300) if b < 1024 else (10 if quick else 40)
        calls = {"auto (2 threads)": (2, lambda s=s, a=a: fp.predict(s, a)),
                 "compiled": (2, lambda s=s, a=a: fp.compiled.predict(s, a)),
                 "torch 2 threads": (2, lambda s=s, a=a: torch_call(s, a)),
                 "torch 1 thread": (1, lambda s=s, a=a: torch_call(s, a))}
        for name, (threads, call) in calls.items():
            torch.set_num_threads(threads)
            out[name][b] = median_ms(call, reps if b < 1024 or name != "compiled" else 5)
        out.setdefault("states + risk head (risk-aware module)", {})[b] = median_ms(
            lambda s=s, a=a: risky.predict_with_risk(s, a), reps)
    torch.set_num_threads(2)
    return out


def floor_ms(cell: str, batch: int = 1024) -> dict[str, float]:
    """Multiply-adds of one call and the time the same products take in torch (2 threads)."""
    gates = 3 if cell == "gru" else 4
    hidden, h, k = 64, 10, 5
    macs = batch * (h * gates * hidden * (INPUT_DIM + hidden) + hidden * k * 20)
    x = torch.randn(batch * h, INPUT_DIM)
    w_ih, w_hh = torch.randn(INPUT_DIM, gates * hidden), torch.randn(hidden, gates * hidden)
    hs = torch.randn(batch, hidden)

    def products():
        x @ w_ih
        for _ in range(h):
            hs @ w_hh

    torch.set_num_threads(2)
    ms = median_ms(products, 40)
    gmacs = batch * h * gates * hidden * (INPUT_DIM + hidden) / (ms * 1e-3) / 1e9
    return {"mflop": 2 * macs / 1e6, "matmul_gmac_s": gmacs, "floor_ms": macs / (gmacs * 1e9) * 1e3}


def training_rate(variant: str, steps: int, predictor: str | None) -> float:
    """Lockstep steps/s of one agent (child process)."""
    from safelane.rl.agent.config import AgentSpec, DDQNConfig, SafetyConfig
    from safelane.rl.agent.trainer import DDQNTrainer
    from safelane.rl.highway.config import HighwayConfig
    from safelane.shield.learned import load_learned_safety

    extra = None
    if predictor:
        extra = {"both": [load_learned_safety(predictor, HighwayConfig(), 10.0, 1)]}
    trainer = DDQNTrainer([AgentSpec(0, variant)], HighwayConfig(), DDQNConfig(learning_starts=1_000),
                          SafetyConfig(), episodes=10**9, eval_every=10**9, eval_episodes=1,
                          extra_modules=extra)
    trainer.counters["next_eval"][:] = np.iinfo(np.int64).max
    for _ in range(1_200):
        trainer.step()
    start = time.perf_counter()
    for _ in range(steps):
        trainer.step()
    return steps / (time.perf_counter() - start)


def child_rate(variant: str, steps: int, predictor: str | None) -> float:
    args = [sys.executable, __file__, "--child", variant, "--steps", str(steps)]
    if predictor:
        args += ["--predictor", predictor]
    return float(subprocess.run(args, capture_output=True, text=True, check=True).stdout.strip())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.add_argument("--json", type=Path, help="also write the figures as JSON")
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--steps", type=int, default=6_000, help=argparse.SUPPRESS)
    p.add_argument("--predictor", help="artifact for the overhead case (default: a random default-size one)")
    args = p.parse_args()
    if args.child:
        print(training_rate(args.child, args.steps, args.predictor))
        return
    results: dict[str, object] = {}
    for cell in ("gru", "lstm"):
        lat = latency(cell, args.quick)
        results[f"latency_ms_{cell}"] = lat
        results[f"floor_{cell}"] = floor_ms(cell)
        print(f"\n{cell} (hidden 64, h 10, k 5): ms per predict call, medians")
        print("| backend | " + " | ".join(f"batch {b}" for b in BATCHES) + " |")
        print("|---|" + "---:|" * len(BATCHES))
        for name, row in lat.items():
            print(f"| {name} | " + " | ".join(f"{row[b]:.3f}" for b in BATCHES) + " |")
        f = results[f"floor_{cell}"]
        print(f"floor at batch 1024: {f['mflop']:.0f} MFLOP at {f['matmul_gmac_s']:.1f} GMAC/s "
              f"(torch matmul, 2 threads) = {f['floor_ms']:.2f} ms")
    with tempfile.TemporaryDirectory() as tmp:
        path = args.predictor or str(save_artifact(Path(tmp) / "p.safetensors", make_predictor("gru").model,
                                                   {"dataset": "bench@v1"}))
        steps = 2_000 if args.quick else 6_000
        reps = 1 if args.quick else 3
        hc = statistics.median(child_rate("handcrafted", steps, None) for _ in range(reps))
        both = statistics.median(child_rate("both", steps, path) for _ in range(reps))
    results["training_steps_s"] = {"handcrafted": hc, "both": both, "slowdown": hc / both}
    print(f"\ntraining, one agent: handcrafted {hc:,.0f} steps/s, both {both:,.0f} steps/s "
          f"-> both takes {hc / both:.2f}x the time (target <= 1.5x)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
