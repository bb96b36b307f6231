"""The docs' tables are the registries' own (``make docs`` writes them)."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tables():
    spec = importlib.util.spec_from_file_location("docs_tables", ROOT / "docs" / "tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_generated_table_matches_its_registry():
    tables = _tables()
    assert tables.stale() == [], "run make docs"


def test_every_registry_table_is_in_the_docs():
    tables = _tables()
    text = "".join(p.read_text() for p in (ROOT / "docs").glob("*.md"))
    for name in tables.TABLES:
        assert f"<!-- generated: {name}" in text and f"<!-- end: {name} -->" in text, name


def test_a_stale_table_is_found_and_rewritten(tmp_path):
    tables = _tables()
    page = tmp_path / "page.md"
    page.write_text("intro\n<!-- generated: sources -->\nold\n<!-- end: sources -->\nafter\n")
    assert tables.stale(tmp_path) == ["page.md"]
    fresh = tables.regenerate(page.read_text())
    assert "| `oracle:N` |" in fresh and fresh.endswith("<!-- end: sources -->\nafter\n")
    page.write_text(fresh)
    assert tables.stale(tmp_path) == []
