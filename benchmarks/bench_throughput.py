"""Issue 29's throughput figures for two checkouts side by side, interleaved: lockstep, MCAP, collect.

Each measurement runs in a fresh process of one checkout (put first on ``PYTHONPATH`` as ``safelane``);
the checkouts alternate case by case and round by round (A B A B ...), so a noisy minute hits both
alike. Reported: the median of ``--repeats`` rounds and the range beside it::

    git worktree add /tmp/base 8a03d8d
    python benchmarks/bench_throughput.py --checkout /tmp/base --checkout . [--repeats 3] [--collect]

Cases:

* ``lockstep A×T``: a trainer of A handcrafted agents (the defaults of ``train-agent``) on T numba
  threads, timed over ``--steps`` lockstep steps after 1,200 warm-up steps (past learning_starts);
  the figure is agent-steps/s (all agents), and ``cost8`` the wall time of 8 agents over 1 for the
  same steps each.
* ``mcap``: ``datasets export-mcap`` of a rule-policy version (``--mcap-episodes``), transitions/s
  of the export itself (the table read excluded).
* ``collect`` (with ``--collect``): the peak RSS of ``collect --policy rule`` at about 1 M and 10 M
  transitions, one thread (one run each: memory is not noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

LOCKSTEP = r"""
import json, sys, time
import numpy as np
from safelane.rl.agent.config import AgentSpec, DDQNConfig, SafetyConfig
from safelane.rl.agent.trainer import DDQNTrainer
from safelane.rl.highway.config import HighwayConfig
n, steps = int(sys.argv[1]), int(sys.argv[2])
trainer = DDQNTrainer([AgentSpec(s, "handcrafted") for s in range(n)], HighwayConfig(), DDQNConfig(),
                      SafetyConfig(), episodes=10**9, eval_every=10**9, eval_episodes=1)
trainer.counters["next_eval"][:] = np.iinfo(np.int64).max  # time training, not evaluation
for _ in range(1200):
    trainer.step()
start = time.perf_counter()
for _ in range(steps):
    trainer.step()
print(json.dumps(n * steps / (time.perf_counter() - start)))
"""

MCAP = r"""
import json, sys, time
from safelane.datasets import mcap
from safelane.datasets.mcap_versions import export_mcap_version
from safelane.datasets.store import DatasetStore
seconds = {}
write = mcap._write_steps
def timed(*args, **kwargs):
    start = time.perf_counter()
    write(*args, **kwargs)
    seconds["write"] = time.perf_counter() - start
mcap._write_steps = timed
_, n = export_mcap_version(DatasetStore(sys.argv[1]), "roll", sys.argv[2])
print(json.dumps(n / seconds["write"]))
"""


def python(checkout_env: dict, code: str, *args, threads: int = 1) -> float:
    """Run ``code`` in a fresh process of a checkout; the number it prints."""
    env = {**checkout_env, **{k: str(threads) for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS",
                                                         "MKL_NUM_THREADS")}}
    out = subprocess.run([sys.executable, "-c", code, *map(str, args)], env=env, capture_output=True,
                         text=True, check=True, timeout=1800)
    return json.loads(out.stdout.strip().splitlines()[-1])


def peak_rss_mb(checkout_env: dict, *args) -> float:
    """Peak RSS (MB) of one safelane command of the checkout, one thread."""
    env = {**checkout_env, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    code = "import sys; from safelane.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run(["/usr/bin/time", "-f", "%M", sys.executable, "-c", code, *map(str, args)],
                          env=env, capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    return float(proc.stderr.strip().splitlines()[-1]) / 1024


def environments(checkouts: list[str], scratch: Path) -> dict[str, dict]:
    """Per checkout, an environment that imports it as ``safelane``."""
    envs = {}
    for i, checkout in enumerate(checkouts):
        link = scratch / f"path{i}"
        link.mkdir()
        (link / "safelane").symlink_to(Path(checkout).resolve())
        envs[checkout] = {**os.environ, "PYTHONPATH": str(link)}
    return envs


def summary(runs: list[float]) -> dict:
    return {"median": statistics.median(runs), "min": min(runs), "max": max(runs), "runs": runs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkout", action="append", required=True, help="a checkout (twice: A and B)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--agents", type=int, nargs="+", default=[1, 8, 24])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--mcap-episodes", type=int, default=300)
    parser.add_argument("--collect", action="store_true", help="also the peak RSS of collect at 1M and 10M")
    parser.add_argument("--json")
    args = parser.parse_args()
    from safelane.core.provenance import blas_kernels, cpu_model

    results: dict = {"cpu": cpu_model(), "blas_kernels": blas_kernels(),
                     "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"), "checkouts": args.checkout}
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder)
        envs = environments(args.checkout, scratch)
        store = scratch / "store"
        peak_rss_mb(envs[args.checkout[-1]], "collect", "--dataset", "roll", "--episodes", args.mcap_episodes,
                    "--policy", "rule", "--store", store, "--no-progress")
        cases = [(f"lockstep {a}x{t}", LOCKSTEP, (a, args.steps), t)
                 for t in args.threads for a in args.agents]
        cases.append(("mcap", MCAP, (store, scratch / "x.mcap"), 1))
        runs = {(c, name): [] for c in args.checkout for name, *_ in cases}
        for round_ in range(args.repeats):
            for name, code, case_args, threads in cases:
                for checkout in args.checkout:  # A B, then A B on the next case
                    runs[checkout, name].append(python(envs[checkout], code, *case_args, threads=threads))
                print(f"round {round_ + 1}: {name}: " + ", ".join(
                    f"{runs[c, name][-1]:,.0f}" for c in args.checkout), flush=True)
        for checkout in args.checkout:
            results[checkout] = {name: summary(runs[checkout, name]) for name, *_ in cases}
        if args.collect:
            for checkout in args.checkout:
                for episodes in (5_500, 55_000):
                    root = scratch / f"c{episodes}"
                    rss = peak_rss_mb(envs[checkout], "collect", "--dataset", "r", "--episodes", episodes,
                                      "--policy", "rule", "--store", root, "--no-progress")
                    results[checkout][f"collect_rss_mb_{episodes}_episodes"] = rss
                    subprocess.run(["rm", "-rf", str(root)], check=True)
                    print(f"{checkout}: collect {episodes} episodes: peak RSS {rss:,.0f} MB", flush=True)
    _print(results, args)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


def _print(results: dict, args) -> None:
    print(f"\n{results['cpu']}; OpenBLAS kernels {results['blas_kernels']}; medians of {args.repeats} "
          f"interleaved rounds [min, max]")
    a, b = args.checkout[0], args.checkout[-1]
    names = [n for n in results[a] if not n.startswith("collect")]
    print(f"| case | {a} | {b} | ratio |\n|---|---:|---:|---:|")
    for name in names:
        ra, rb = results[a][name], results[b][name]
        print(f"| {name} | {ra['median']:,.0f} [{ra['min']:,.0f}, {ra['max']:,.0f}] | "
              f"{rb['median']:,.0f} [{rb['min']:,.0f}, {rb['max']:,.0f}] | "
              f"{rb['median'] / ra['median']:.2f}x |")
    for checkout in args.checkout:
        r = results[checkout]
        for t in args.threads:
            one, eight = r.get(f"lockstep 1x{t}"), r.get(f"lockstep 8x{t}")
            if one and eight:  # wall time of 8 agents over 1 for the same steps each
                print(f"{checkout}: {t} thread(s): 8 agents cost {8 * one['median'] / eight['median']:.2f}x "
                      f"the wall time of 1")
        if all(f"lockstep 8x{t}" in r for t in (1, 2)):
            print(f"{checkout}: 8 agents, 2 threads over 1: "
                  f"{r['lockstep 8x2']['median'] / r['lockstep 8x1']['median']:.2f}x")


if __name__ == "__main__":
    main()
