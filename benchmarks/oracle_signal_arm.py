"""Does a perfect predictor make the paper's mechanism work? Training arms compared paired by seed.

Reads one ``evaluate --json`` output of several train-agent runs (``--agent A --agent B ...``, each with
the same seeds: agent i of every run starts from the same weights and meets the same evaluation
episodes) and compares every run with the first: per seed, each endpoint pooled over the densities,
then the paired t-interval over seeds of the difference and the seeds a two-sided paired t-test would
need for 80 % power to detect the observed difference. The rows of ``evaluate --json`` come in the order
of its ``--agent`` runs, each run's agents in seed order, so ``--arms`` names them in that order.

    .venv/bin/python benchmarks/oracle_signal_arm.py --rows runs/arm-eval.json \\
        --arms handcrafted,both,both-oracle16 --out benchmarks/figures/oracle_signal
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from safelane.training.reports.seed_stats import paired_sd, paired_t, seeds_for_power

ENDPOINTS = {"collision_rate": "collision rate", "responsible_rate": "ego-responsible rate",
             "mean_speed_mps": "speed [m/s]", "mean_return": "return"}
"""The endpoints compared, pooled over densities per seed."""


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
             "difference: mean [95 % paired t-interval]; seeds for 80 % power to detect the observed "
             "difference.", "",
             "| arm | endpoint | mean | vs base | verdict | seeds for 80 % power |",
             "|---|---|---:|---|---|---:|"]
    report = {}
    for arm in arms:
        for e, label in ENDPOINTS.items():
            a = data[arm][e]
            if arm == base:
                lines.append(f"| {arm} | {label} | {a.mean():.4f} | | | |")
                continue
            d = paired_t(a, data[base][e])
            sd = paired_sd(a[:, None], data[base][e][:, None])
            try:
                need = seeds_for_power(abs(d.mean), sd) if d.mean and sd > 0 else math.inf
            except ValueError:   # more than 10,000
                need = math.inf
            report[f"{arm}.{e}"] = {**d.to_dict(), "seeds_for_power": need}
            lo, hi = d.ci95
            lines.append(f"| {arm} | {label} | {a.mean():.4f} | {d.mean:+.4f} [{lo:+.4f}, {hi:+.4f}] | "
                         f"{d.verdict} | {need} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "arms.md").write_text("\n".join(lines) + "\n")
    (args.out / "arms.json").write_text(json.dumps(report, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
