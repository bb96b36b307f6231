"""Simulated coverage of the engine's intervals (issue 39): every regime, number of seeds and quantity.

Prints the markdown table of ``benchmarks/RESULTS.md`` ("Intervals a statistician signs"): coverage and
both tails of the paired t-interval (differences) and the paired Fieller interval (relative changes),
20,000 simulated paired experiments a cell (:mod:`safelane.training.reports.coverage`). Run from the
repository root:

    .venv/bin/python benchmarks/interval_coverage.py
"""

from __future__ import annotations

import argparse

import numpy as np

from safelane.training.reports.coverage import DENSITIES, REGIMES, SEEDS, coverage, draw_cells


def stratified_coverage(seeds: int, reps: int = 1000, n_boot: int = 2000, seed: int = 0) -> float:
    """Coverage of the stratified seed bootstrap the engine used from 20 seeds on, before issue 39.

    The normal generator (a seed effect shared across the densities, correlated 0.5 between the
    variants), resampled as it did: seeds independently within each density, 95 % percentile interval
    of the pooled difference.
    """
    rng = np.random.default_rng(seed)
    a, b, truth, _ = draw_cells("normal", rng, reps, seeds, seed_sd=2.0)
    cols, covered = np.arange(len(DENSITIES))[None, None, :], 0
    for a_cells, b_cells in zip(a, b, strict=True):
        idx = rng.integers(0, seeds, size=(n_boot, seeds, len(DENSITIES)))
        diff = a_cells[idx, cols].mean(axis=1).mean(axis=-1) - b_cells[idx, cols].mean(axis=1).mean(axis=-1)
        lo, hi = np.quantile(diff, [0.025, 0.975])
        covered += lo <= truth <= hi
    return covered / reps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=20_000, help="simulated experiments a cell")
    args = parser.parse_args()
    print("| regime | quantity | " + " | ".join(f"{n} seeds" for n in SEEDS) + " |")
    print("|---|---|" + "---|" * len(SEEDS))
    for generator, seed_sd in REGIMES:
        cells = {n: coverage(generator, n, reps=args.reps, seed=n, seed_sd=seed_sd) for n in SEEDS}
        for k, quantity in enumerate(("difference", "relative")):
            text = []
            for n in SEEDS:
                c = cells[n][k]
                tails = max(abs(c.below - 0.025), abs(c.above - 0.025))
                goal = abs(c.coverage - 0.95) <= 0.015 and tails <= 0.015
                cell = f"{c.coverage:.1%} ({c.below:.1%} / {c.above:.1%})"
                text.append(cell if goal else f"**{cell}**")
            print(f"| {generator} (seed sd {seed_sd:g}) | {quantity} | " + " | ".join(text) + " |")
    old = ", ".join(f"{stratified_coverage(n):.1%} at {n} seeds" for n in (20, 32))
    print(f"\nThe former stratified seed bootstrap, normal generator, 1,000 experiments: {old}.")
    print("\nEach cell: coverage (share of intervals wholly below the truth / wholly above it); **bold**: "
          "outside the goal of 95 % ± 1.5 and each tail 2.5 % ± 1.5.")


if __name__ == "__main__":
    main()
