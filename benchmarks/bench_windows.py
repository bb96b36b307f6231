"""Windows of versions larger than memory: throughput and peak memory, streamed vs in memory.

Each case runs in its own process (so its peak RSS, ``VmHWM``, is its own) on versions made by
``collect`` (see RESULTS.md for the commands)::

    loader   one pass over the training windows (batches of 512), no model: windows/s and peak RSS
    fit      ``fit-rnn`` for one epoch (GRU 64, h 10, k 5): training windows/s and peak RSS
    report   ``predictor-report`` of a frozen predictor (``--predictor``): seconds and peak RSS

``in-memory`` builds every window first (today's path); ``streamed`` gathers them from row groups with
``--memory-mb`` as the cap (a quarter of it the cache).

Usage::

    python benchmarks/bench_windows.py --store /tmp/bigstore --case loader --mode streamed \\
        --dataset big20m --memory-mb 256
    python benchmarks/bench_windows.py --store /tmp/bigstore --all    # every case of RESULTS.md
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM), MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def loader(store_root: str, dataset: str, mode: str, memory_mb: float) -> dict:
    """One pass over the training windows."""
    from safelane.datasets.store import DatasetStore
    from safelane.predictor.data import load_windows
    from safelane.predictor.lightning import WindowBatches
    from safelane.predictor.streamed_fit import open_stream

    store = DatasetStore(store_root)
    imports_mb = peak_rss_mb()
    start = time.perf_counter()
    if mode == "in-memory":

        data = load_windows(store, dataset, 10, 5)
        train = data.windows.split(seed=0)[0]
        batches = WindowBatches(data.windows, train, 512, True, 0)
    else:
        stream = open_stream(store, dataset, 10, 5, memory_mb)
        train = stream.split(seed=0)[0]
        batches = stream.batches(train, 512, True, 0)
    opened = time.perf_counter() - start
    start, served = time.perf_counter(), 0
    for batch in batches:
        served += len(batch[0])
    seconds = time.perf_counter() - start
    assert served == (len(train) if mode == "in-memory" else stream.count(train))
    return {"open_s": round(opened, 1), "pass_s": round(seconds, 1), "windows": served,
            "windows_per_s": round(served / seconds), "peak_rss_mb": round(peak_rss_mb()),
            "rss_after_imports_mb": round(imports_mb), "rows": store.manifest(dataset).rows}


def fit(store_root: str, dataset: str, mode: str, memory_mb: float) -> dict:
    """One epoch of fit-rnn."""
    from safelane.datasets.store import DatasetStore
    from safelane.training.runtime.configs import FitConfig
    from safelane.training.stages.fitting import fit_rnn

    store = DatasetStore(store_root)
    imports_mb = peak_rss_mb()
    cfg = FitConfig(dataset, max_epochs=1, memory_mb=memory_mb if mode == "streamed" else None)
    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        summary = fit_rnn(cfg, store, run_dir, progress=False)
        total = time.perf_counter() - start
    return {"total_s": round(total, 1), "train_s": summary.fit_seconds,
            "train_windows": summary.windows["train"],
            "train_windows_per_s": round(summary.windows["train"] / summary.fit_seconds),
            "peak_rss_mb": round(peak_rss_mb()), "rss_after_imports_mb": round(imports_mb),
            "rows": store.manifest(dataset).rows, "model_ade_m": round(summary.summary["model_ade_m"], 4)}


def report(store_root: str, dataset: str, mode: str, memory_mb: float, predictor: str) -> dict:
    """predictor-report on every window (in memory) or on a sample within the cap (streamed)."""
    from safelane.datasets.store import DatasetStore
    from safelane.predictor.scoring import predictor_report

    store = DatasetStore(store_root)
    imports_mb = peak_rss_mb()
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        result, _ = predictor_report(predictor, store, dataset, out,
                                     memory_mb=memory_mb if mode == "streamed" else None)
        total = time.perf_counter() - start
    return {"total_s": round(total, 1), "windows_scored": result["windows"], "split": result["split"],
            "peak_rss_mb": round(peak_rss_mb()), "rss_after_imports_mb": round(imports_mb),
            "rows": store.manifest(dataset).rows, "model_ade_m": round(result["summary"]["model_ade_m"], 4)}


ALL = [("loader", "in-memory", "big1m"), ("loader", "streamed", "big1m"), ("loader", "streamed", "big20m"),
       ("fit", "in-memory", "big1m"), ("fit", "streamed", "big1m"),
       ("report", "in-memory", "big1m"), ("report", "streamed", "big1m"), ("report", "streamed", "big20m")]
"""The cases of RESULTS.md (one epoch of a 20 M fit is ~35 min of GRU steps here: not in the set)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--case", choices=("loader", "fit", "report"), default="loader")
    parser.add_argument("--predictor", default="runs/paper-a/predictor/predictor.safetensors",
                        help="the artifact the report case scores (h 10, k 5)")
    parser.add_argument("--only", default="", help="with --all: run only the cases of this kind")
    parser.add_argument("--mode", choices=("in-memory", "streamed"), default="streamed")
    parser.add_argument("--dataset", default="big1m")
    parser.add_argument("--memory-mb", type=float, default=256.0)
    parser.add_argument("--all", action="store_true", help="run every case of RESULTS.md, one process each")
    args = parser.parse_args()
    if not args.all:
        if args.case == "report":
            print(json.dumps(report(args.store, args.dataset, args.mode, args.memory_mb, args.predictor)))
        else:
            run = loader if args.case == "loader" else fit
            print(json.dumps(run(args.store, args.dataset, args.mode, args.memory_mb)))
        return
    for case, mode, dataset in ALL:
        if args.only and case != args.only:
            continue
        out = subprocess.run([sys.executable, __file__, "--store", args.store, "--case", case, "--mode", mode,
                              "--dataset", dataset, "--memory-mb", str(args.memory_mb), "--predictor",
                              str(Path(args.predictor).resolve())],
                             capture_output=True, text=True, cwd=ROOT)
        result = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else \
            {"error": out.stderr.strip().splitlines()[-1:]}
        print(json.dumps({"case": case, "mode": mode, "dataset": dataset, **result}), flush=True)


if __name__ == "__main__":
    main()
