"""Classify the rule policy's collisions: cut-ins (partner moving laterally) vs rear-endings.

Runs ``--episodes`` episodes (seeds 0, 1, ...) of the ``rule`` policy and, for each collision,
reports whether the partner was changing lanes in the colliding step, whether it was an aggressive
driver and whether it was ahead of the ego one step before.

    python benchmarks/collision_causes.py [--episodes 1000] [--traffic 5:25]
"""

from __future__ import annotations

import argparse
import collections
from dataclasses import replace

import numpy as np

from safelane.rl.highway import kernel as K
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import RulePolicy
from safelane.rl.highway.sim import HighwaySim


def classify(cfg: HighwayConfig, episodes: int) -> tuple[int, collections.Counter]:
    policy, causes = RulePolicy(cfg), collections.Counter()
    width = cfg.collision_width_m - K.GEOMETRY_EPS_M
    for seed in range(episodes):
        sim = HighwaySim(1, cfg, autoreset=False)
        _, states = sim.reset(seeds=[seed])
        for _ in range(cfg.episode_steps):
            before = sim.kinematics()
            aggressive = sim._veh[0, :, K.V_AGG] > 0.5  # benchmark-only peek at the driver type
            r = sim.step(policy.act(states, states))
            states = r.states
            if r.truncations[0]:
                break
            if r.terminations[0]:
                after = sim.kinematics()
                hit = np.abs(after.dx_m[0]) < cfg.collision_length_m
                hit &= np.abs(after.y_m[0] - after.ego_y_m[0]) < width
                i = np.flatnonzero(hit)[0]
                lateral = after.y_m[0, i] != before.y_m[0, i]  # partner was changing lanes
                causes[("cut-in" if lateral else "rear-ending",
                        "aggressive" if aggressive[i] else "normal",
                        "ahead" if before.dx_m[0, i] > 0 else "behind")] += 1
                break
    return int(sum(causes.values())), causes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--traffic", default="5:25")
    args = parser.parse_args()
    lo, hi = (int(x) for x in args.traffic.split(":"))
    cfg = HighwayConfig()
    cfg = replace(cfg, traffic=replace(cfg.traffic, count_min=lo, count_max=hi))
    total, causes = classify(cfg, args.episodes)
    print(f"{total} collisions in {args.episodes} rule episodes (traffic {lo}:{hi})")
    for key, count in causes.most_common():
        print(f"  {' / '.join(key):40s} {count}")


if __name__ == "__main__":
    main()
