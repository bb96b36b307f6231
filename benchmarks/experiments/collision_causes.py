"""Classify a scripted policy's collisions with the simulator's own attribution (cause and RSS fault).

Runs ``--episodes`` episodes (seeds 0, 1, ...) of the ``rule`` policy (or ``--policy``) and counts its
collisions by class (``ego_rear_end``, ``ego_lane_change``, ``cut_in``, ``rear_ended``) and by whether
the ego was responsible by RSS (docs/simulator.md, "Collisions and responsibility").

    python benchmarks/experiments/collision_causes.py [--episodes 1000] [--traffic 5:25] [--policy rule]
"""

from __future__ import annotations

import argparse
import collections
from dataclasses import replace

from safelane.rl.agent.evaluation import run_episodes
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import make_policy


def classify(cfg: HighwayConfig, episodes: int, policy: str = "rule") -> tuple[int, collections.Counter]:
    """Collisions in ``episodes`` episodes and their counts by (cause, responsible)."""
    records = run_episodes(make_policy(policy, cfg, seed=0), episodes, cfg, num_envs=min(256, episodes),
                           seed=0).episodes
    causes = collections.Counter((r.collision_cause, "ego responsible" if r.responsible else "not the ego's")
                                 for r in records if r.collided)
    return int(sum(causes.values())), causes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--traffic", default="5:25")
    parser.add_argument("--policy", default="rule")
    args = parser.parse_args()
    lo, hi = (int(x) for x in args.traffic.split(":"))
    cfg = HighwayConfig()
    cfg = replace(cfg, traffic=replace(cfg.traffic, count_min=lo, count_max=hi))
    total, causes = classify(cfg, args.episodes, args.policy)
    print(f"{total} collisions in {args.episodes} {args.policy} episodes (traffic {lo}:{hi})")
    for key, count in causes.most_common():
        print(f"  {' / '.join(key):40s} {count}")


if __name__ == "__main__":
    main()
