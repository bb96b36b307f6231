"""Does a perfect predictor make the paper's mechanism work? Training arms compared paired by seed.

Reads one ``evaluate --json`` output of several train-agent runs (``--agent A --agent B ...``, each with
the same seeds: agent i of every run starts from the same weights and meets the same evaluation
episodes) and compares every run with the first: per seed, each endpoint pooled over the densities,
then the paired t-interval over seeds of the difference and the seeds a two-sided paired t-test would
need for 80 % power to detect a **pre-specified** change of :data:`DETECT_CHANGE` of the base's mean (the
goal's -30 %; not the observed difference, whose "power" is a function of its p-value alone). The
rows of ``evaluate --json`` come in the order of its ``--agent`` runs, each run's agents in seed order,
so ``--arms`` names them in that order.

    .venv/bin/python benchmarks/experiments/oracle_signal_arm.py --rows runs/arm-eval.json \\
        --arms handcrafted,both,both-oracle16 --out benchmarks/figures/oracle_signal
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from safelane.training.reports.seed_stats import holm, paired_sd, paired_t, seeds_for_power

ENDPOINTS = {"collision_rate": "collision rate", "responsible_rate": "ego-responsible rate",
             "mean_speed_mps": "speed [m/s]", "mean_return": "return"}
"""The endpoints compared, pooled over densities per seed."""
FAMILIES = {"safety": ("collision_rate", "responsible_rate"), "cost": ("mean_speed_mps", "mean_return")}
"""Holm families: each endpoint group over every arm against the base (family-wise 5 %)."""
DETECT_CHANGE = 0.30
"""The change, as a share of the base arm's mean, that the power column is computed for (fixed before any
run: the goal's 30 % fewer collisions)."""


def per_seed(rows: list[dict], arms: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """``{arm: {endpoint: (seeds,)}}`` from rows in ``--agent`` order."""
    chunk = len(rows) // len(arms)
    if chunk * len(arms) != len(rows):
        raise SystemExit(f"{len(rows)} rows do not split into {len(arms)} arms")
    out = {}
    for i, arm in enumerate(arms):
        mine = rows[i * chunk:(i + 1) * chunk]
        seeds = sorted({r["policy"] for r in mine}, key=lambda p: int(p.rsplit("seed", 1)[1]))
        out[arm] = {e: np.array([np.mean([r[e] for r in mine if r["policy"] == s]) for s in seeds])
                    for e in ENDPOINTS}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=Path, required=True, help="evaluate --json output of the runs")
    parser.add_argument("--arms", required=True, help="comma-separated names of the runs, in --agent order")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    arms = args.arms.split(",")
    data = per_seed(json.loads(args.rows.read_text()), arms)
    base = arms[0]
    seeds = len(data[base]["collision_rate"])
    lines = [f"Arms against `{base}`, paired by seed ({seeds} seeds); mean per seed pooled over densities; "
             f"difference: mean [95 % paired t-interval]; seeds for 80 % power to detect a pre-specified "
             f"{DETECT_CHANGE:.0%} change of the base's mean.", "",
             "| arm | endpoint | mean | vs base | verdict | Holm (family: safety or cost endpoints) "
             "| seeds for 80 % power (pre-specified) |",
             "|---|---|---:|---|---|---|---:|"]
    report, diffs = {}, {}
    for arm in arms[1:]:
        for e in ENDPOINTS:
            diffs[arm, e] = paired_t(data[arm][e], data[base][e])
    adjusted = {}
    for endpoints in FAMILIES.values():
        keys = [(arm, e) for arm in arms[1:] for e in endpoints]
        adjusted.update(zip(keys, holm([diffs[k] for k in keys]), strict=True))
    for arm in arms:
        for e, label in ENDPOINTS.items():
            a = data[arm][e]
            if arm == base:
                lines.append(f"| {arm} | {label} | {a.mean():.4f} | | | | |")
                continue
            d = diffs[arm, e]
            sd = paired_sd(a[:, None], data[base][e][:, None])
            target = DETECT_CHANGE * abs(d.base)
            try:
                need = seeds_for_power(target, sd) if target > 0 and sd > 0 else math.inf
            except ValueError:   # more than 10,000
                need = math.inf
            report[f"{arm}.{e}"] = {**d.to_dict(), "holm_verdict": adjusted[arm, e], "seeds_for_power": need,
                                    "power_for_change": DETECT_CHANGE}
            lo, hi = d.ci95
            lines.append(f"| {arm} | {label} | {a.mean():.4f} | {d.mean:+.4f} [{lo:+.4f}, {hi:+.4f}] | "
                         f"{d.verdict} | {adjusted[arm, e]} | {need} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "arms.md").write_text("\n".join(lines) + "\n")
    (args.out / "arms.json").write_text(json.dumps(report, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
