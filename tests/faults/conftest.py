"""Shared helpers of the fault suite (``pytest -m slow tests/faults``).

Every test here drives the real command line in real subprocesses. Kills are exact: the environment
variable ``SAFELANE_CRASH_AT`` names a crash point (see ``safelane.core.failpoints``) at which the
process SIGKILLs itself. At the end of a session the suite prints how many cases of each matrix it
tried and how many held (the counts quoted in benchmarks/RESULTS.md; the tally lives in
``tests/conftest.py``, which pytest-xdist's controller loads).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from filelock import FileLock

ROOT = Path(__file__).resolve().parents[2]


def cli(*args, crash: str | None = None, cwd: Path | None = None, timeout: float = 600,
        env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``python cli.py ARGS`` (killed at crash point ``crash`` if given)."""
    full_env = {**os.environ, **(env or {})}
    full_env.pop("SAFELANE_CRASH_AT", None)
    if crash is not None:
        full_env["SAFELANE_CRASH_AT"] = crash
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, env=full_env)


def killed(result: subprocess.CompletedProcess) -> bool:
    """Whether the process died of SIGKILL."""
    return result.returncode == -signal.SIGKILL


def assert_one_line_error(result: subprocess.CompletedProcess, code: int = 2) -> str:
    """The single stderr line of a refused command (exit ``code``, no traceback)."""
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == code, (result.returncode, result.stderr, result.stdout)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "error" in lines[0], lines[0]
    return lines[0]


def tree(path: Path) -> dict[str, str]:
    """``relative path -> sha256`` of every file below ``path`` (to prove nothing was written)."""
    out = {}
    for p in sorted(Path(path).rglob("*")):
        if p.is_file():
            out[str(p.relative_to(path))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def csv_rows(path: Path) -> list[dict]:
    """The rows of a CSV file."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def checkpoint_arrays(run_dir: Path) -> dict:
    """The verified arrays of a run's final checkpoint."""
    from safelane.training.runtime.checkpoint import load_checkpoint

    return load_checkpoint(run_dir, "checkpoint")[0]


def without_timing(obj):
    """JSON data less wall-clock fields and artifact hashes (an artifact records its fit time)."""
    timing = {"wall_s", "fit_seconds", "env_steps_per_s", "created_at", "sha256"}
    if isinstance(obj, dict):
        return {k: without_timing(v) for k, v in obj.items() if k not in timing}
    if isinstance(obj, list):
        return [without_timing(v) for v in obj]
    return obj


METRIC_REL_TOL = 1e-5
"""Relative tolerance of float metrics in recovered stage records. A frozen predictor scored on the
same windows has three times (in CI, never reproduced here) given an ADE that differed between
processes, by up to 1.1e-6 relative, the size of float32 rounding carried through an LSTM; MKL's
reproducibility mode is now pinned (``safelane.predictor``), this is the margin left for what it does
not cover. Everything a stage decides (datasets, artifacts' settings, counts, evaluations) is exact."""

METRIC_ABS_TOL = 1e-6
"""Absolute tolerance beside :data:`METRIC_REL_TOL`, for the paired differences of two metrics (model
ADE minus constant-velocity ADE, and their intervals). Near a tie the difference is small and the
operands' rounding is not: CI once saw -2.46962e-4 against -2.46972e-4 after a kill at ``stage:fit``,
1e-8 m apart: a relative 4e-5 of the difference, float32 rounding of the ADEs themselves."""


def assert_same_records(got, want, where: str = "") -> None:
    """Stage records equal: floats to the metric tolerances (NaN equal to NaN), all else exactly."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), f"{where}: keys differ"
        for k in want:
            assert_same_records(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{where}: lengths differ"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_same_records(g, w, f"{where}[{i}]")
    elif isinstance(want, float) and not isinstance(got, bool):
        assert isinstance(got, float | int), f"{where}: {got!r} != {want!r}"
        assert (math.isnan(got) and math.isnan(want)) or math.isclose(
            got, want, rel_tol=METRIC_REL_TOL, abs_tol=METRIC_ABS_TOL), \
            f"{where}: {got!r} != {want!r}"
    else:
        assert type(got) is type(want) and got == want, f"{where}: {got!r} != {want!r}"


def read_json(path: Path):
    """Parsed JSON of a file."""
    return json.loads(Path(path).read_text())


def built_once(tmp_path_factory, name: str, build: Callable[[Path], None]) -> Path:
    """A directory ``shared-NAME`` filled by ``build(DIR)`` once per test session, for every xdist worker.

    For the uninterrupted reference runs that the cases of a matrix compare with: they are only read,
    so the workers of one session share them (the first to ask builds while the others wait on a file
    lock). A build that failed is started again, from an empty directory, by the next worker that asks.
    """
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # this session's directory, above each worker's own
    path, built = base / f"shared-{name}", base / f"shared-{name}.built"
    with FileLock(f"{path}.lock"):
        if not built.exists():
            shutil.rmtree(path, ignore_errors=True)
            path.mkdir()
            build(path)
            built.touch()
    return path
