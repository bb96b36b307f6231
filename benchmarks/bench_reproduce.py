"""``reproduce`` stage by stage for two checkouts side by side: where the paper's pipeline spends its time.

    git worktree add /tmp/base 8a03d8d
    python benchmarks/bench_reproduce.py --checkout /tmp/base --checkout . --scale quick [--scale paper]

For each scale, each checkout runs ``reproduce --scale S`` in a fresh process (its checkout first on
``PYTHONPATH`` as ``safelane``), the checkouts alternating (A B, then A B again with ``--repeats``).
``quick`` runs twice per checkout and round: ``cold`` after the checkout's numba cache is removed (a
fresh clone; compilation included) and ``warm`` right after (what a second run, or a run after ``make
install``'s compile step, waits). Reported per run: the wall time of the command and each stage's
(``stages.json``). Both are one thread of numba per agent batch as the command chooses (``--threads``
left at every core).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_throughput import environments  # benchmarks/ is on sys.path when this runs as a script

MAIN = "import sys; from safelane.cli import main; sys.exit(main(sys.argv[1:]))"
STAGES = ("handcrafted", "collect", "fit", "none", "both", "evaluate", "report")


def clear_numba_cache(checkout: Path) -> int:
    """Remove a checkout's numba cache files (as in a fresh clone); returns how many."""
    files = [p for p in checkout.rglob("*") if p.suffix in (".nbi", ".nbc") and ".venv" not in p.parts]
    for p in files:
        p.unlink()
    return len(files)


def run(env: dict, scale: str, out: Path) -> dict:
    """One reproduce: its wall seconds and each stage's."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", MAIN, "reproduce", "--scale", scale, "--out", str(out),
                           "--no-progress"], env=env, capture_output=True, text=True, timeout=4 * 3600)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    done = json.loads((out / "stages.json").read_text())["done"]
    return {"wall_s": round(wall, 1), **{s: done[s].get("wall_s") for s in STAGES if s in done}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkout", action="append", required=True)
    parser.add_argument("--scale", action="append", choices=("quick", "paper"), required=True)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--json")
    args = parser.parse_args()
    from safelane.core.provenance import blas_kernels, cpu_model

    results: dict = {"cpu": cpu_model(), "blas_kernels": blas_kernels(), "runs": []}
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder)
        envs = environments(args.checkout, scratch)
        for scale in args.scale:
            for round_ in range(args.repeats):
                for checkout in args.checkout:
                    kinds = ("cold", "warm") if scale == "quick" else ("cold",)
                    for kind in kinds:
                        if kind == "cold":
                            clear_numba_cache(Path(checkout))
                        out = scratch / f"{scale}-{round_}-{len(results['runs'])}"
                        row = {"checkout": checkout, "scale": scale, "kind": kind,
                               **run(envs[checkout], scale, out)}
                        results["runs"].append(row)
                        print(json.dumps(row), flush=True)
                        subprocess.run(["rm", "-rf", str(out)], check=True)
    print(f"\n{results['cpu']}; OpenBLAS kernels {results['blas_kernels']}")
    print("| checkout | scale | cache | wall | " + " | ".join(STAGES) + " |")
    print("|---|---|---|---:|" + "---:|" * len(STAGES))
    for r in results["runs"]:
        print(f"| {r['checkout']} | {r['scale']} | {r['kind']} | {r['wall_s']:.0f} s | "
              + " | ".join(f"{r[s]:.0f}" if r.get(s) is not None else "-" for s in STAGES) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
