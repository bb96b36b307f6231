"""Run the examples in every module's docstrings: each module whose source holds one is collected."""

import doctest
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP = {".venv", "build", "tests", "benchmarks", "examples", "__pycache__"}


def modules_with_examples(root: Path = ROOT) -> list[str]:
    """Every package module (not tests, benchmarks or examples) whose source has a ``>>>`` line."""
    found = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).parts
        if SKIP & set(parts) or path.name == "cli.py":
            continue
        if any(line.lstrip().startswith(">>> ") for line in path.read_text().splitlines()):
            found.append("safelane." + ".".join(path.relative_to(root).with_suffix("").parts).removesuffix(
                ".__init__"))
    return found


MODULES = modules_with_examples()


def test_the_collection_finds_the_modules_with_examples():
    """The search itself: well past the 19 modules the list used to name by hand."""
    assert {"safelane.core.definitions", "safelane.shield.specs", "safelane.training.reports.seed_stats"} <= \
        set(MODULES)
    assert len(MODULES) >= 30


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0
    assert result.failed == 0
