"""Export times of one version: MCAP (Foxglove), Minari and D4RL-style HDF5, and the Parquet read they share.

    python benchmarks/bench_export.py --store runs/paper-a/store --dataset rollouts@v1 [--repeats 3]

Each export runs in this process through the same functions the CLI calls, written to a temporary
directory; the figure is the median wall time of ``--repeats`` runs and transitions per second.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from safelane.datasets.exports import export_d4rl, export_minari
from safelane.datasets.mcap_versions import export_mcap_version
from safelane.datasets.store import DatasetStore


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", required=True)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    store = DatasetStore(args.store)
    rows = store.manifest(args.dataset).rows
    cases = {
        "read (verified Parquet -> Arrow)": lambda d: store.read_table(args.dataset),
        "d4rl-hdf5": lambda d: export_d4rl(store, args.dataset, d / "x.hdf5"),
        "minari": lambda d: export_minari(store, args.dataset, d / "minari"),
        "mcap": lambda d: export_mcap_version(store, args.dataset, d / "x.mcap"),
    }
    out = {"dataset": args.dataset, "rows": rows, "seconds": {}}
    for name, case in cases.items():
        times = []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as folder:
                start = time.perf_counter()
                case(Path(folder))
                times.append(time.perf_counter() - start)
        out["seconds"][name] = statistics.median(times)
        print(f"{name}: {out['seconds'][name]:.2f} s ({rows / out['seconds'][name]:,.0f} transitions/s, "
              f"median of {args.repeats})", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
