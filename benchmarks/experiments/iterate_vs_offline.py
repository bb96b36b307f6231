"""Iterative retraining vs the offline predictor of ``reproduce``, at equal total episodes (issue 7).

Starting from a finished ``reproduce`` directory: run ``iterate`` from its predictor for the same
total number of training episodes as its ``both`` agents (seed 0), then compare

- collisions per density after training (the same evaluation episodes as ``reproduce``), and
- both predictors' error on fresh rollouts of the iterated agent (the newest policy's data).

    python benchmarks/experiments/iterate_vs_offline.py --repro runs/repro --out runs/iterate-vs-offline \\
        [--iterations 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cli(*args: str) -> str:
    """Run ``cli.py`` and return its stdout (fails loudly)."""
    result = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"cli.py {' '.join(args)} failed:\n{result.stderr}")
    return result.stdout


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repro", type=Path, required=True, help="a finished reproduce --out directory")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--collect-episodes", type=int, default=500)
    args = p.parse_args()

    stages = json.loads((args.repro / STAGES).read_text())
    scale = stages["scale"]
    offline = stages["done"]["fit"]["artifact"]
    per_iteration = -(-scale["episodes"] // args.iterations)
    loop = args.out / "loop"
    cli("iterate", "--iterations", str(args.iterations), "--episodes-per-iteration", str(per_iteration),
        "--collect-episodes", str(args.collect_episodes), "--from-predictor", offline, "--run-dir", str(loop),
        "--no-progress")
    state = json.loads((loop / "iterate.json").read_text())
    final = state["iterations"][-1]["fit"]["artifact"]
    store = ["--store", str(loop / "store")]
    fresh = cli("collect", "--agent", str(loop / "agent"), "--episodes", "300", "--dataset", "newest",
                "--seed", "55000000", *store, "--no-progress").strip()
    reports = {}
    for name, artifact in (("offline", offline), ("iterative", final)):
        out = json.loads(cli("predictor-report", "--predictor", artifact, "--dataset", fresh, *store,
                             "--out", str(args.out / f"report-{name}"), "--json"))
        reports[name] = out["summary"]
    evaluation = json.loads(cli("evaluate", "--agent", str(loop / "agent"), "--episodes",
                                str(scale["eval_episodes"]), "--out", str(args.out / "eval"), "--json",
                                "--no-progress"))
    offline_rows = [r for r in json.loads((args.repro / "eval" / "rows.json").read_text())
                    if r["policy"] == "both/seed0"]
    summary = {"episodes_each": scale["episodes"], "iterations": args.iterations,
               "per_iteration": per_iteration, "newest_data": fresh, "predictors": reports,
               "collisions": {"offline": _rates(offline_rows), "iterative": _rates(evaluation)}}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))


def _rates(rows: list[dict]) -> list[dict]:
    return [{"traffic": r["traffic"], "episodes": r["episodes"], "collisions": r["collisions"],
             "rate": r["collision_rate"], "ci95": r["collision_ci95"], "return": r["mean_return"]}
            for r in rows]


STAGES = "stages.json"

if __name__ == "__main__":
    main()
