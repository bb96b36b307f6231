"""Start-up time of the commands a person runs by hand: ``--help`` and the ``datasets`` actions.

Each command is a fresh ``python cli.py ...`` process; the figure is the median wall time of
``--repeats`` runs (after one warm-up run that fills the OS file cache and numba's cache). With
``--baseline REV`` the same commands run, alternating, from a git worktree of that revision (its
own small store, written by its own ``collect``), so the two are measured side by side on one
machine.

    python benchmarks/bench_cli.py [--repeats 5] [--baseline cec32a3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from safelane.core.provenance import cpu_model

ROOT = Path(__file__).resolve().parents[1]
TOP_LEVEL = ("simulate", "train-agent", "evaluate", "collect", "fit-rnn", "record", "predictor-report",
             "reproduce", "iterate")
COMMANDS = {
    "--help": ["--help"],
    "datasets list": ["datasets", "list"],
    "datasets show": ["datasets", "show", "d@v1"],
    "datasets diff": ["datasets", "diff", "d@v1", "d@v2"],
    **{f"{name} --help": [name, "--help"] for name in TOP_LEVEL},
}
"""What is timed: the first four have a 0.4 s budget, every ``--help`` 0.3 s."""


class Checkout:
    """A copy of safelane to run: the working tree, or a worktree of a revision."""

    def __init__(self, name: str, root: Path, env: dict[str, str], store: Path) -> None:
        self.name, self.root, self.env, self.store = name, root, env, store

    def run(self, args: list[str]) -> float:
        start = time.perf_counter()
        r = subprocess.run([sys.executable, str(self.root / "cli.py"), *args, *self._store_arg(args)],
                           capture_output=True, text=True, env=self.env)
        wall = time.perf_counter() - start
        if r.returncode != 0:
            raise SystemExit(f"{self.name}: {' '.join(args)} failed: {r.stderr.strip()[-300:]}")
        return wall

    def _store_arg(self, args: list[str]) -> list[str]:
        return ["--store", str(self.store)] if args[0] == "datasets" else []

    def make_store(self) -> None:
        for parent in ([], ["--parent", "d@v1"]):
            cmd = [sys.executable, str(self.root / "cli.py"), "collect", "--policy", "rule", "--episodes",
                   "8", "--num-envs", "4", "--dataset", "d", "--store", str(self.store), "--no-progress",
                   *parent]
            subprocess.run(cmd, check=True, capture_output=True, env=self.env)


def baseline(rev: str, work: Path) -> Checkout:
    """A worktree of ``rev`` imported as ``safelane`` through PYTHONPATH (ahead of the editable install)."""
    tree = work / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True,
                   capture_output=True)
    pkg = work / "pkg"
    pkg.mkdir()
    (pkg / "safelane").symlink_to(tree)
    env = {**os.environ, "PYTHONPATH": str(pkg)}
    probe = subprocess.run([sys.executable, "-c", "import safelane.datasets as d; print(d.__file__)"],
                           capture_output=True, text=True, env=env, check=True).stdout
    if str(tree) not in probe and str(pkg) not in probe:
        raise SystemExit(f"the baseline imports {probe.strip()}, not {tree}")
    return Checkout(rev, tree, env, work / "store-baseline")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", help="git revision to time side by side")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as tmp:
        work = Path(tmp)
        checkouts = [Checkout("working tree", ROOT, dict(os.environ), work / "store")]
        if args.baseline:
            checkouts.append(baseline(args.baseline, work))
        try:
            for c in checkouts:
                c.make_store()
            times = {c.name: {k: [] for k in COMMANDS} for c in checkouts}
            for c in checkouts:
                for argv in COMMANDS.values():
                    c.run(argv)  # warm-up
            for _ in range(args.repeats):
                for c in checkouts:  # alternate, so drift in the machine's load hits both alike
                    for key, argv in COMMANDS.items():
                        times[c.name][key].append(c.run(argv))
        finally:
            if args.baseline:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(work / "baseline")], capture_output=True)
    medians = {c: {k: statistics.median(v) for k, v in t.items()} for c, t in times.items()}
    report = {"cpu": cpu_model(), "repeats": args.repeats, "median_s": medians}
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"CPU: {report['cpu']}; median of {args.repeats} fresh processes each")
    names = list(medians)
    print(f"{'command':<22}" + "".join(f"{n:>16}" for n in names) + ("   ratio" if len(names) == 2 else ""))
    for key in COMMANDS:
        row = f"{key:<22}" + "".join(f"{medians[n][key]:>15.3f}s" for n in names)
        if len(names) == 2:
            row += f"   {medians[names[1]][key] / medians[names[0]][key]:>5.1f}x"
        print(row)


if __name__ == "__main__":
    main()
