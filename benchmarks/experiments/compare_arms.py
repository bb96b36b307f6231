"""Compare a new training arm with the arms of a reproduction, per density, with seed-level intervals.

Issue 13's question: does the risk-aware learned module (``train-agent --learned-signal risk``) collide
less than the paper's ``both`` at each traffic density, and at what speed? The arms must share seeds and
evaluation episodes (``evaluate`` seeds episode b at a density with ``seed + b`` for every policy).
Each density gets every arm's mean collision rate over seeds with its seed-bootstrap interval, and the
new arm against each reference arm a paired seed-level interval of the difference (``lower``,
``higher`` or ``tie`` when it holds 0); the pooled collision rate, speed and return likewise.

    .venv/bin/python benchmarks/experiments/compare_arms.py --reference runs/paper-a/eval/rows.json \\
        --arm both-risk=runs/limit/both-risk-eval.json --out benchmarks/figures/risk_aware
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safelane.training.reports.seed_stats import CONDITIONING, mean_interval, paired_effect, pooled  # noqa: E402

FIELDS = {"collision_rate": "collision rate", "mean_speed_mps": "speed [m/s]", "mean_return": "return"}
"""The evaluation quantities compared, per seed and density."""


def tables(rows: list[dict], arm_names: dict[str, str]
           ) -> tuple[dict[str, dict[str, np.ndarray]], list, list]:
    """Per arm and field, the ``(seeds, densities)`` values (``arm_names``: a policy's variant -> arm)."""
    seeds = sorted({int(r["policy"].split("seed")[-1]) for r in rows})
    densities = sorted({int(r["traffic"]) for r in rows})
    out: dict[str, dict[str, np.ndarray]] = {}
    for variant, arm in arm_names.items():
        by = {(int(r["policy"].split("seed")[-1]), int(r["traffic"])): r for r in rows
              if r["policy"].split("/")[0] == variant}
        if len(by) != len(seeds) * len(densities):
            raise SystemExit(f"{arm}: {len(by)} evaluations, expected {len(seeds)} seeds x {len(densities)}")
        grid = {f: np.array([[float(by[(s, d)][f]) for d in densities] for s in seeds]) for f in FIELDS
                if f != "collision_rate"}
        grid["collision_rate"] = np.array([[by[(s, d)]["collisions"] / by[(s, d)]["episodes"]
                                            for d in densities] for s in seeds])
        out[arm] = grid
    return out, seeds, densities


def compare(t: dict, new: str, densities: list[int]) -> dict:
    """Per density and pooled: intervals of every arm and paired effects of ``new`` vs each other arm."""
    result: dict = {"densities": densities, "arms": {}, "vs": {}}
    for arm, grid in t.items():
        lo, hi = mean_interval(grid["collision_rate"])
        result["arms"][arm] = {"collision_rate": grid["collision_rate"].mean(axis=0).tolist(),
                               "collision_ci95": [lo.tolist(), hi.tolist()],
                               **{f"pooled_{f}": float(pooled(grid[f])) for f in FIELDS}}
    for ref in t:
        if ref == new:
            continue
        per = [paired_effect(t[new]["collision_rate"][:, k:k + 1], t[ref]["collision_rate"][:, k:k + 1])
               for k in range(len(densities))]
        result["vs"][ref] = {
            "per_density": [{"traffic": d, "difference": e.difference, "ci95": e.difference_ci95,
                             "verdict": e.verdict, "a_values": list(e.a_values), "b_values": list(e.b_values)}
                            for d, e in zip(densities, per, strict=True)],
            **{f"pooled_{f}": _effect(paired_effect(t[new][f], t[ref][f])) for f in FIELDS}}
    return result


def _effect(e) -> dict:
    return {"relative": e.estimate, "relative_ci95": e.ci95, "difference": e.difference,
            "ci95": e.difference_ci95, "verdict": e.verdict, "reason": e.reason,
            "a_values": list(e.a_values), "b_values": list(e.b_values)}


def markdown(result: dict, new: str) -> str:
    """Tables of the comparison."""
    d = result["densities"]
    lines = ["| arm | " + " | ".join(f"{x} vehicles" for x in d) + " | pooled speed [m/s] | pooled return |",
             "|---|" + "---:|" * (len(d) + 2)]
    for arm, a in result["arms"].items():
        cells = [f"{m:.4f} [{lo:.4f}, {hi:.4f}]" for m, lo, hi in
                 zip(a["collision_rate"], *a["collision_ci95"], strict=True)]
        lines.append(f"| {arm} | " + " | ".join(cells) + f" | {a['pooled_mean_speed_mps']:.2f} | "
                     f"{a['pooled_mean_return']:.1f} |")
    lines += ["", f"| {new} minus | " + " | ".join(f"{x} vehicles" for x in d) + " | pooled collisions | "
              "pooled speed | pooled return |", "|---|" + "---|" * (len(d) + 3)]
    for ref, v in result["vs"].items():
        cells = [f"{p['difference']:+.4f} [{p['ci95'][0]:+.4f}, {p['ci95'][1]:+.4f}] {p['verdict']}"
                 for p in v["per_density"]]
        pooled_cells = [_cell(v[f"pooled_{f}"], relative=f != "mean_return") for f in FIELDS]
        lines.append(f"| {ref} | " + " | ".join(cells + pooled_cells) + " |")
    lines += ["", f"Paired t-intervals over seeds (relative changes: paired Fieller); every comparison is "
              f"exploratory (unadjusted); every interval is {CONDITIONING}."]
    return "\n".join(lines)


def _cell(e: dict, relative: bool) -> str:
    """An effect as ``estimate [lo, hi] verdict``: relative (returns are negative: their difference)."""
    if relative:
        lo, hi = e["relative_ci95"]
        if not (np.isfinite(lo) and np.isfinite(hi)):
            return f"{e['relative']:+.1%} [unbounded] {e['verdict']}"
        return f"{e['relative']:+.1%} [{lo:+.1%}, {hi:+.1%}] {e['verdict']}"
    return f"{e['difference']:+.1f} [{e['ci95'][0]:+.1f}, {e['ci95'][1]:+.1f}] {e['verdict']}"


def figure(result: dict, path: Path) -> None:
    """Collision rate per density, every arm with its seed-level interval."""
    d = np.array(result["densities"], dtype=float)
    fig, ax = plt.subplots(figsize=(7, 4))
    width = (d[1] - d[0]) / (len(result["arms"]) + 1) if len(d) > 1 else 1.0
    for i, (arm, a) in enumerate(result["arms"].items()):
        x = d + (i - (len(result["arms"]) - 1) / 2) * width
        m = np.array(a["collision_rate"])
        lo, hi = (np.array(v) for v in a["collision_ci95"])
        ax.errorbar(x, m, yerr=[m - lo, hi - m], fmt="o", capsize=3, label=arm)
    ax.set_xlabel("traffic vehicles")
    ax.set_ylabel("collision rate (mean over seeds)")
    ax.set_title("Evaluation collisions per density\n(95 % t-intervals over seeds)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", required=True, help="rows.json of a reproduction's evaluation")
    parser.add_argument("--arm", required=True, help="NAME=evaluate --json output of the new arm's run")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    name, path = args.arm.split("=", 1)
    reference = json.loads(Path(args.reference).read_text())
    new_rows = [{**r, "policy": r["policy"].replace(r["policy"].split("/")[0], name, 1)}
                for r in json.loads(Path(path).read_text())]
    arms = {v: v for v in ("none", "handcrafted", "both")} | {name: name}
    t, seeds, densities = tables(reference + new_rows, arms)
    result = {"seeds": seeds, **compare(t, name, densities)}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "comparison.json").write_text(json.dumps(result, indent=1))
    figure(result, args.out / "collisions_per_density.png")
    text = markdown(result, name)
    (args.out / "comparison.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
