"""What a predictive shield costs: evaluation time behind each shield against the handcrafted one alone.

The same agent drives the same episodes behind every shield; the runs are interleaved (handcrafted,
then each predictive shield, repeated), and each shield's cost is the median over repeats of its
time divided by the handcrafted run of the same repeat (this machine's speed drifts; a ratio within
one repeat does not).

    .venv/bin/python benchmarks/bench_shields.py --agent runs/paper/handcrafted \\
        --shield handcrafted+risk:runs/paper/fit/predictor.safetensors@0.3 --shield handcrafted+oracle:16@0.3
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from pathlib import Path

from safelane.core.provenance import cpu_model


def timed(named, spec: str, episodes: int, traffic: int, seed: int) -> tuple[float, int]:
    """Wall seconds of ``episodes`` episodes behind ``spec`` and the lockstep steps they took."""
    from safelane.rl.agent.evaluation import run_episodes
    from safelane.training.stages.evaluation import runtime_shield

    traffic_cfg = replace(named.highway.traffic, count_min=traffic, count_max=traffic)
    highway = replace(named.highway, traffic=traffic_cfg)
    named = replace(named, shield=spec)
    start = time.perf_counter()
    shield = runtime_shield(named, highway, episodes, seed)
    result = run_episodes(named.policy, episodes, highway, episodes, seed, shield=shield)
    return time.perf_counter() - start, result.env_steps // episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", required=True, help="a train-agent run directory (its first seed drives)")
    parser.add_argument("--shield", action="append", required=True, help="a predictive shield (repeat)")
    parser.add_argument("--episodes", type=int, default=200, help="episodes per timed run (one batch)")
    parser.add_argument("--traffic", type=int, default=15, help="vehicles per episode")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=3_000_000)
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = parser.parse_args()

    from safelane.training.runtime.agent_runs import load_agents

    named = load_agents(Path(args.agent))[0]
    timed(named, "handcrafted", 4, args.traffic, args.seed)       # compile and warm the kernels
    for spec in args.shield:
        timed(named, spec, 4, args.traffic, args.seed)
    shields = ["handcrafted", *args.shield]
    wall: dict[str, list[float]] = {s: [] for s in shields}
    steps: dict[str, int] = {}
    for _ in range(args.repeats):
        for spec in shields:   # interleaved: every repeat times every shield
            seconds, steps[spec] = timed(named, spec, args.episodes, args.traffic, args.seed)
            wall[spec].append(seconds)
    rows = []
    for spec in shields:
        ratios = [w / h for w, h in zip(wall[spec], wall["handcrafted"], strict=True)]
        rows.append({"shield": spec, "median_s": statistics.median(wall[spec]), "min_s": min(wall[spec]),
                     "max_s": max(wall[spec]), "ratio_median": statistics.median(ratios),
                     "ratio_range": [min(ratios), max(ratios)], "steps_per_episode": steps[spec]})
    print(f"{cpu_model()}; {args.episodes} episodes of {args.traffic} vehicles, one batch, "
          f"{args.repeats} interleaved repeats")
    print("| shield | median s [min, max] | × handcrafted (median [range]) |")
    print("|---|---|---|")
    for r in rows:
        lo, hi = r["ratio_range"]
        print(f"| `{r['shield']}` | {r['median_s']:.2f} [{r['min_s']:.2f}, {r['max_s']:.2f}] | "
              f"{r['ratio_median']:.2f} [{lo:.2f}, {hi:.2f}] |")
    if args.out is not None:
        record = {"cpu": cpu_model(), "episodes": args.episodes, "traffic": args.traffic,
                  "repeats": args.repeats, "rows": rows}
        args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
