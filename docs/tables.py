"""The docs' generated tables, written from the registries that own them.

``python docs/tables.py`` (``make docs``) rewrites every section between
``<!-- generated: NAME ... -->`` and ``<!-- end: NAME -->`` in docs/*.md; ``--check`` only reports the
stale ones (exit 1), as ``tests/test_docs_tables.py`` does.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from pathlib import Path

DOCS = Path(__file__).resolve().parent


def _sources() -> str:
    from safelane.shield.specs import markdown_table

    return markdown_table()


def _formats() -> str:
    from safelane.datasets.formats import markdown_table

    return markdown_table()


TABLES: dict[str, Callable[[], str]] = {"sources": _sources, "formats": _formats}
"""Each generated section's name and what writes it."""

_SECTION = re.compile(r"(<!-- generated: (?P<name>[\w-]+)[^>]*-->\n)(?P<body>(?:.*?\n)?)"
                      r"(<!-- end: (?P=name) -->)", re.DOTALL)


def regenerate(text: str) -> str:
    """``text`` with every generated section rewritten."""
    return _SECTION.sub(lambda m: m.group(1) + TABLES[m.group("name")]() + "\n" + m.group(4), text)


def stale(docs: Path = DOCS) -> list[str]:
    """The docs pages whose generated sections differ from their registries."""
    return [p.name for p in sorted(docs.glob("*.md")) if regenerate(p.read_text()) != p.read_text()]


def main(argv: list[str]) -> int:
    """Rewrite the stale pages (or, with ``--check``, name them and fail)."""
    pages = stale()
    if "--check" in argv:
        for name in pages:
            print(f"docs/{name}: a generated table is stale (run make docs)")
        return 1 if pages else 0
    for name in pages:
        path = DOCS / name
        path.write_text(regenerate(path.read_text()))
        print(f"rewrote docs/{name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
