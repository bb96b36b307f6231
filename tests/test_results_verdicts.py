"""benchmarks/RESULTS.md quotes the verdicts the new engine gives the stored shield reports: every row that
``benchmarks/experiments/verdicts_before_after.py`` prints is in it, as printed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_changed_verdict_the_script_finds_is_listed_in_results():
    out = subprocess.run([sys.executable, "benchmarks/experiments/verdicts_before_after.py"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120, check=True).stdout
    results = (ROOT / "benchmarks" / "RESULTS.md").read_text()
    rows = [line for line in out.splitlines() if line.startswith("| ") and "`" in line]
    assert len(rows) == 18
    for line in out.splitlines():
        if line.strip():
            assert line in results, line
