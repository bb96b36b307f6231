"""Soak test of clean process exit: run CLI commands many times and count their exit statuses.

Issue 11: ``datasets validate`` and ``predictor-report`` sometimes printed their result and then
aborted at interpreter exit (status 134, "terminate called without an active exception"), more
often on a loaded machine. This script builds a small store and a tiny predictor in a temporary
directory, runs both commands ``--runs`` times each in fresh subprocesses (optionally with the
other cores kept busy by ``--load``), prints the counts of exit statuses and the stderr of any
failure, and exits 1 if any run did not exit 0.

    python benchmarks/soak_exit.py [--runs 200] [--load]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

CLI = Path(__file__).resolve().parents[1] / "cli.py"
TIMEOUT_S = 300


def cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """Run ``python cli.py ARGS`` in a fresh interpreter.

    Args:
        args: the command line after ``cli.py``.
        cwd: working directory of the subprocess.

    Returns:
        The finished process, with stdout and stderr captured as text.
    """
    return subprocess.run([sys.executable, str(CLI), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=TIMEOUT_S)


def label(args: list[str]) -> str:
    """A short name of a command line: ``datasets validate`` or ``predictor-report``."""
    return " ".join(args[:2] if args[0] == "datasets" else args[:1])


def describe(status: int | str) -> str:
    """An exit status as text; a negative one (killed by a signal) names the signal: -6 (SIGABRT)."""
    if isinstance(status, int) and status < 0:
        return f"{status} ({signal.Signals(-status).name})"
    return str(status)


def build_fixture(work: Path) -> tuple[list[str], list[str]]:
    """Collect a small dataset and fit a tiny predictor on it.

    Args:
        work: an empty directory to build in.

    Returns:
        The ``datasets validate`` and ``predictor-report`` command lines to soak.

    Raises:
        SystemExit: if building the fixture fails.
    """
    store = str(work / "store")
    steps = [
        ["collect", "--policy", "rule", "--episodes", "30", "--dataset", "d", "--store", store,
         "--num-envs", "16", "--no-progress"],
        ["fit-rnn", "--dataset", "d", "--store", store, "--run-dir", str(work / "pred"),
         "--max-epochs", "1", "--history", "4", "--horizon", "2", "--no-progress"],
    ]
    for step in steps:
        done = cli(step, work)
        if done.returncode != 0:
            sys.exit(f"fixture step `cli.py {' '.join(step)}` failed ({done.returncode}):\n{done.stderr}")
    return (["datasets", "validate", "d", "--store", store],
            ["predictor-report", "--predictor", str(work / "pred" / "predictor.safetensors"),
             "--dataset", "d", "--store", store, "--out", str(work / "report")])


def soak(args: list[str], runs: int, cwd: Path) -> tuple[Counter, list[str]]:
    """Run one command ``runs`` times.

    Args:
        args: the command line after ``cli.py``.
        runs: how many times to run it.
        cwd: working directory of the subprocesses.

    Returns:
        Counts of exit statuses ("timeout" for a run past the limit), and the distinct stderr
        texts of the failed runs.
    """
    statuses: Counter = Counter()
    failures: list[str] = []
    for i in range(1, runs + 1):
        try:
            done = cli(args, cwd)
            status, stderr = done.returncode, done.stderr
        except subprocess.TimeoutExpired:
            status, stderr = "timeout", f"no exit within {TIMEOUT_S} s"
        statuses[status] += 1
        if status != 0 and stderr.strip() not in failures:
            failures.append(stderr.strip())
        if i % 25 == 0 or i == runs:
            print(f"  {label(args)}: {i}/{runs} runs", file=sys.stderr, flush=True)
    return statuses, failures


def main() -> None:
    """Build the fixture, soak both commands and report; exit 1 on any failed run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="runs per command (default 200)")
    parser.add_argument("--load", action="store_true",
                        help="keep the other cores busy with busy-loop subprocesses during the soak")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="soak-exit-") as tmp:
        work = Path(tmp)
        commands = build_fixture(work)
        loaders = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                   for _ in range(max(1, (os.cpu_count() or 2) - 1) if args.load else 0)]
        try:
            results = [(command, *soak(command, args.runs, work)) for command in commands]
        finally:
            for loader in loaders:
                loader.kill()
                loader.wait()
    bad = 0
    for command, statuses, failures in results:
        counts = ", ".join(f"{describe(status)}: {n}" for status, n in sorted(statuses.items(), key=str))
        load = " under load" if args.load else ""
        print(f"{label(command)}: {args.runs} runs{load}; exit statuses {counts}")
        for text in failures:
            print("  stderr of a failed run:\n    " + "\n    ".join(text.splitlines()[-5:]))
        bad += args.runs - statuses[0]
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
