"""benchmarks/ as RESULTS.md describes it: every maintained benchmark has its make target, every finished
experiment is archived with the section holding its results, and the contents list every section."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"
RESULTS = (BENCHMARKS / "RESULTS.md").read_text()


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but ``-`` and ``_`` dropped, spaces to ``-``."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_contents_list_every_section_in_order():
    sections = [line[3:] for line in RESULTS.splitlines() if line.startswith("## ")]
    contents = RESULTS.split("## Contents", 1)[1].split("\n## ", 1)[0]
    assert re.findall(r"\]\(#([^)]+)\)", contents) == [slug(s) for s in sections if s != "Contents"]


def _target(script: Path) -> str:
    name = script.stem
    return name.removeprefix("bench_") if name.startswith("bench_") else name


@pytest.mark.parametrize("script", sorted(BENCHMARKS.glob("*.py")), ids=lambda p: p.name)
def test_every_maintained_benchmark_has_its_make_target(script):
    target = f"bench-{_target(script)}"
    assert f"`make {target}" in RESULTS, f"{script.name} is not in RESULTS.md's table of benchmarks"
    dry = subprocess.run(["make", "-n", target], cwd=ROOT, capture_output=True, text=True)
    assert f"benchmarks/{script.name}" in dry.stdout, dry.stdout + dry.stderr


@pytest.mark.parametrize("script", sorted((BENCHMARKS / "experiments").glob("*.py")), ids=lambda p: p.name)
def test_every_archived_experiment_names_its_command_and_results(script):
    row = next((line for line in RESULTS.splitlines() if line.startswith(f"| `experiments/{script.name}`")),
               None)
    assert row is not None, f"{script.name} is not in RESULTS.md's table of experiments"
    sections = [line.lstrip("#").strip() for line in RESULTS.splitlines() if line.startswith(("## ", "### "))]
    named = row.rstrip(" |").rsplit("|", 1)[1].split(";")
    assert all(any(s.startswith(n.strip()) for s in sections) for n in named), row
    assert f"benchmarks/experiments/{script.name}" in script.read_text(), "its docstring's command"
