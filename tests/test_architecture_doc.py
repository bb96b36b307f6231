"""docs/architecture.md is true: its module table names every module of every package, and only
modules that exist; the modules it names in the text exist too."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "architecture.md"
SKIP = {".venv", "build", "tests", "benchmarks", "examples", "docs", "__pycache__"}


def packages(root: Path = ROOT) -> dict[str, set[str]]:
    """Every package directory (``safelane`` for the root) and its modules."""
    found = {}
    for init in root.rglob("__init__.py"):
        directory = init.parent
        parts = directory.relative_to(root).parts
        if SKIP & set(parts) or any(p.endswith(".egg-info") for p in parts):
            continue
        name = "safelane" if directory == root else directory.relative_to(root).as_posix()
        found[name] = {p.stem for p in directory.glob("*.py") if p.stem != "__init__"}
    return found


def documented(text: str) -> dict[str, set[str]]:
    """The table of "Every module": ``| `package` | `a`, `b` |`` rows."""
    section = text.split("## Every module", 1)[1]
    rows = re.findall(r"^\| `([\w/]+)` \| (.+) \|$", section, re.MULTILINE)
    return {package: set(re.findall(r"`(\w+)`", modules)) for package, modules in rows}


def test_the_module_table_is_every_package_and_module():
    assert documented(PAGE.read_text()) == packages()


def test_every_dotted_module_the_page_names_exists():
    text = PAGE.read_text()
    named = set(re.findall(r"`safelane\.([\w.]+)`", text)) | set(re.findall(r"`safelane\.([\w.]+)\.", text))
    missing = []
    for dotted in named:
        parts = dotted.split(".")
        for cut in range(len(parts), 0, -1):  # the longest prefix that is a module or a package
            path = ROOT.joinpath(*parts[:cut])
            if path.with_suffix(".py").exists() or (path / "__init__.py").exists():
                break
        else:
            missing.append(dotted)
    assert not missing, missing


def test_the_checks_catch_a_missing_and_an_invented_module(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "a.py").write_text("")
    (tmp_path / "__init__.py").write_text("")
    assert packages(tmp_path) == {"safelane": set(), "pkg": {"a"}}
    page = "## Every module\n\n| package | modules |\n|---|---|\n| `pkg` | `a`, `b` |\n"
    assert documented(page) == {"pkg": {"a", "b"}} != packages(tmp_path)
