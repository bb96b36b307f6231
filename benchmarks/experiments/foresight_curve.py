"""What data buys: the share of the oracle's gain against labelled episodes and the labelling oracle's N.

Reads shield reports of the same agents on the same evaluation episodes (the base shield's rows are
the same in each, which this script checks) and writes, for every named per-action artifact, its
collisions avoided and its share of the oracle's (the oracle line of the first report) with the paired
Fieller interval over agents (issue 41; benchmarks/RESULTS.md, "Foresight that ranks the
alternatives")::

    python benchmarks/experiments/foresight_curve.py --report s1 s3 --oracle oracle:16 \\
        --point 300=pa300 1000=pa1000 3000=pa3000 6000=pa6000 10000=pa10000 "3000 (N=1)=pa3000-n1" \\
        --out budget.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from safelane.training.reports.foresight import share_interval


def _lines(report: Path) -> list[dict]:
    return json.loads((report / "shields.json").read_text())["shields"]


def _avoided(line: dict) -> np.ndarray:
    d = line["differences"]["collision_rate"]
    return (np.array(d["b"]) - np.array(d["a"])) * 1000.0


def _f(value: float | None) -> str:
    return "-" if value is None else f"{value:+.1f}"


def budget_table(reports: list[Path], oracle: str, points: list[tuple[str, str]]) -> str:
    """The markdown table of the data-budget curve."""
    lines = [ln for r in reports for ln in _lines(r)]
    bases = {tuple(ln["differences"]["collision_rate"]["b"]) for ln in lines}
    if len(bases) != 1:
        raise SystemExit("the reports' base shields differ (other agents or episodes): not comparable")
    orc = next(ln for ln in lines if ln["source"] == oracle and ln["shield"].endswith("@0.3"))
    y = _avoided(orc)
    out = ["| labelled episodes | artifact | collisions avoided /1000 ep | share of "
           f"`{oracle}`'s gain [95 % Fieller] | Δ ego-responsible /1000 ep |", "|---|---|---|---|---|"]
    for label, artifact in points:
        line = next(ln for ln in lines if ln["source"] == f"risk:{artifact}/predictor.safetensors"
                    and not ln["shield"].endswith("@recorded"))
        x = _avoided(line)
        lo, hi = share_interval(x, y)
        a = line["avoided_per_1000"]
        r = line["differences"]["responsible_rate"]
        per_1000 = [None if v is None else v * 1000 for v in (r["mean"], *r["ci95"])]
        out.append(f"| {label} | `{artifact}` | {_f(a['mean'])} [{_f(a['ci95'][0])}, {_f(a['ci95'][1])}] | "
                   f"{x.mean() / y.mean():.2f} [{lo:.2f}, {hi:.2f}] | {_f(per_1000[0])} "
                   f"[{_f(per_1000[1])}, {_f(per_1000[2])}] {r['verdict']} |")
    out.append(f"\n`{oracle}` avoids {y.mean():.1f} per 1,000 episodes on these agents.")
    return "\n".join(out) + "\n"


def pooled_lines(reports: list[Path]) -> list:
    """Every line of the reports as a :class:`~safelane.training.reports.shields.ShieldLine`, once each."""
    from safelane.training.reports.seed_stats import recompute
    from safelane.training.reports.shields import ShieldLine

    seen, out = set(), []
    for line in (ln for r in reports for ln in _lines(r)):
        if line["shield"] in seen:
            continue
        seen.add(line["shield"])
        out.append(ShieldLine(line["shield"], line["source"], line["threshold"], line["values"],
                              {k: recompute(v) for k, v in line["differences"].items()},
                              {k: recompute(v) for k, v in line["open_loop"].items()},
                              agents=tuple(line["agents"])))
    return out


def ade_correlation(lines: list, ade: dict[str, float], headline: float = 0.3, seed: int = 0) -> dict:
    """Spearman of ``-ADE`` (one figure per source, from its predictor report) with collisions avoided.

    The interval resamples the agents of the closed-loop values (the ADEs are held fixed).
    """
    from safelane.training.reports.foresight import BOOTSTRAP, _avoided, spearman

    at = [ln for ln in lines if ln.threshold == headline and ln.source in ade
          and not ln.shield.endswith("@recorded")]
    values = -np.array([ade[ln.source] for ln in at])
    avoided = np.stack([_avoided(ln) for ln in at])
    draws = np.random.default_rng(seed).integers(0, avoided.shape[1], size=(BOOTSTRAP, avoided.shape[1]))
    boot = np.array([spearman(values, avoided[:, d].mean(axis=1)) for d in draws])
    lo, hi = np.percentile(boot[np.isfinite(boot)], [2.5, 97.5])
    return {"metric": "ADE (sign flipped; from predictor-report)",
            "rho": spearman(values, avoided.mean(axis=1)), "ci95": [float(lo), float(hi)], "sources": len(at)}


def correlation_table(reports: list[Path], headline: float = 0.3, ade: dict[str, float] | None = None) -> str:
    """Spearman of each open-loop metric with collisions avoided over every source of the reports."""
    from safelane.training.reports.foresight import correlations

    rows = ["| metric | Spearman ρ with collisions avoided | 95 % bootstrap over agents | sources |",
            "|---|---:|---|---:|"]
    lines = pooled_lines(reports)
    found = list(correlations(lines, headline).values())
    if ade:
        found.append(ade_correlation(lines, ade, headline))
    for entry in found:
        lo, hi = entry["ci95"]
        rows.append(f"| {entry['metric']} | {entry['rho']:+.2f} | [{lo:+.2f}, {hi:+.2f}] | "
                    f"{entry['sources']} |")
    return "\n".join(rows) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--report", nargs="+", required=True, type=Path, help="shield-report directories")
    parser.add_argument("--oracle", default="oracle:16", help="the oracle whose gain the shares are of")
    parser.add_argument("--point", nargs="+", required=True, help="LABEL=ARTIFACT_DIR, one per budget")
    parser.add_argument("--ade", nargs="*", default=[], help="SOURCE=METRES: each point source's ADE")
    parser.add_argument("--out", type=Path, help="also write the table here")
    args = parser.parse_args()
    points = [tuple(p.split("=", 1)) for p in args.point]
    ade = {k: float(v) for k, v in (a.rsplit("=", 1) for a in args.ade)}
    table = budget_table(args.report, args.oracle, points) + "\n" + correlation_table(args.report, ade=ade)
    print(table)
    if args.out:
        args.out.write_text(table)


if __name__ == "__main__":
    main()
