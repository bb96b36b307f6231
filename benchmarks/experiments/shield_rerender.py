"""Does this checkout render a stored shield report byte for byte from its rows? (issue 40)

A shield report (``shield-report`` or ``evaluate --shield A --shield B``) keeps its rows: every shield
behind every agent at every density in ``evaluation.csv``, the per-agent open-loop scores in
``shields.json``. This script writes each report again from those rows with this checkout's code
(:func:`safelane.training.reports.shields.rerender`) and compares every file it writes with the
stored one. A report made by another commit then shows whether the two commits render alike. Run
from the repository root:

    .venv/bin/python benchmarks/experiments/shield_rerender.py --report runs/shields-headline
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from safelane.training.reports.shields import rerender


def compare(report: Path) -> dict[str, bool | None]:
    """``{file: identical}`` for every file the re-render writes (None: the report does not keep it)."""
    with tempfile.TemporaryDirectory() as tmp:
        again = Path(tmp) / "again"
        rerender(report, again)
        return {p.name: p.read_bytes() == (report / p.name).read_bytes() if (report / p.name).exists()
                else None for p in sorted(again.iterdir())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--report", type=Path, action="append", required=True,
                        help="a shield report directory (repeatable)")
    parser.add_argument("--json", type=Path, help="also write the comparison here")
    args = parser.parse_args()
    results = {str(r): compare(r) for r in args.report}
    print("| report | file | byte for byte |\n|---|---|---|")
    for report, files in results.items():
        for name, same in files.items():
            word = "not kept by the report" if same is None else "identical" if same else "**differs**"
            print(f"| `{report}` | `{name}` | {word} |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    raise SystemExit(0 if all(same is not False for f in results.values() for same in f.values()) else 1)


if __name__ == "__main__":
    main()
