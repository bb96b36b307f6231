"""The verdicts of the stored shield reports under the new engine (issue 39): Holm families, relative bounds.

The reports in ``benchmarks/figures/shields/`` were made with the paired t-interval over 8 agents, which
the engine keeps, so every unadjusted difference verdict stands. What changes is read from the stored
files alone: each comparison's p-value follows from its mean, its t-interval and its number of agents
(``se = (hi - lo) / (2 t)``), so the Holm-adjusted verdicts of each family (the lines at the report's
headline τ; safety endpoints and cost endpoints; ``training.reports.shields.FAMILIES``) are exact. The
relative intervals are not: the paired Fieller interval needs each agent's values, which those files did
not keep (they do now), so the script lists only the relative bounds that came out reversed (negative
bases). Run from the repository root:

    .venv/bin/python benchmarks/experiments/verdicts_before_after.py
"""

from __future__ import annotations

import json
from pathlib import Path

from oracle_signal_arm import FAMILIES as ARM_FAMILIES
from scipy.stats import t

from safelane.training.reports.seed_stats import holm_adjust, t_critical
from safelane.training.reports.shields import FAMILIES

FIGURES = Path(__file__).resolve().parents[1] / "figures" / "shields"
REPORTS = ("headline.json", "validation_threshold.json", "fronts.json")
ARMS = "oracle_signal_arms.json"


def p_of(entry: dict) -> float:
    """The two-sided paired t-test's p-value behind a stored mean and t-interval over ``seeds`` agents."""
    lo, hi = entry["ci95"]
    n = entry["seeds"]
    if lo is None or hi is None or n < 2 or not hi > lo:
        return 1.0
    se = (hi - lo) / (2.0 * t_critical(n))
    return float(2.0 * t.sf(abs(entry["mean"]) / se, n - 1))


def changes(cells: list[tuple[str, str, dict]]) -> list[tuple[str, str, str, str]]:
    """``(where, endpoint, old, new)`` for each cell of one family whose Holm verdict differs."""
    adjusted = holm_adjust([p_of(c) for _, _, c in cells], [c["mean"] for _, _, c in cells])
    return [(where, e, c["verdict"], new) for (where, e, c), new in zip(cells, adjusted, strict=True)
            if new != c["verdict"]]


def shield_report(name: str) -> tuple[list[tuple[str, str, str, str]], list[str], int]:
    """The Holm changes, the reversed relative bounds and the family sizes of one stored report."""
    report = json.loads((FIGURES / name).read_text())
    members = [ln for ln in report["shields"] if ln["threshold"] == report["headline_threshold"]]
    out, sizes = [], 0
    for endpoints in FAMILIES.values():
        cells = [(ln["shield"], e, ln["differences"][e]) for ln in members for e in endpoints]
        sizes += len(cells)
        out += changes(cells)
    reversed_bounds = [f"{ln['shield']} {e}" for ln in report["shields"] for e, d in ln["differences"].items()
                       if None not in d["relative_ci95"] and d["relative_ci95"][0] > d["relative_ci95"][1]]
    return out, reversed_bounds, sizes


def main() -> None:
    rows = ["| report | comparison | endpoint | before (unadjusted) | after (Holm in its family) |",
            "|---|---|---|---|---|"]
    notes = []
    for name in REPORTS:
        found, reversed_bounds, size = shield_report(name)
        notes.append(f"- `{name}`: {size} comparisons in its two families, {len(found)} of their verdicts "
                     f"change under Holm; {len(reversed_bounds)} of its relative intervals had reversed "
                     "bounds (negative bases)")
        rows += [f"| {name} | `{w}` | {e} | {old} | **{new}** |" for w, e, old, new in found]
    arms = json.loads((FIGURES / ARMS).read_text())
    for endpoints in ARM_FAMILIES.values():
        cells = [(*k.split("."), v) for k, v in arms.items() if k.split(".")[1] in endpoints]
        rows += [f"| {ARMS} | `{w}` | {e} | {old} | **{new}** |" for w, e, old, new in changes(cells)]
    print("\n".join(rows + [""] + notes))


if __name__ == "__main__":
    main()
