"""Collection throughput, bytes on disk and windowing time of rollout datasets.

Collects ``--episodes`` episodes with a DDQN greedy policy (fresh weights: inference cost is what
matters here) behind the handcrafted shield at the default batch of 256 environments, writes them
as one dataset version, then reports transitions/s (rollout + Parquet writing), bytes per transition
with and without the raw kinematics columns, and the time to load the version into window tensors.

    python benchmarks/bench_collect.py [--episodes 5400] [--store /tmp/bench-store]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time

import numpy as np

from safelane.datasets.rollouts import episodes_to_columns
from safelane.datasets.store import DatasetStore
from safelane.datasets.windows import SequenceWindows
from safelane.rl.agent import qnet
from safelane.rl.agent.policy import GreedyQPolicy
from safelane.rl.agent.rollout import record_episodes
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.rl.highway.config import HighwayConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5400)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--store")
    args = parser.parse_args()
    root = args.store or tempfile.mkdtemp(prefix="bench-store-")
    store = DatasetStore(root)
    cfg = HighwayConfig()
    policy = GreedyQPolicy(qnet.init_params([0])[0])
    shield = HandcraftedSafety(cfg, penalty=0.0)
    record_episodes(policy, 8, cfg, 8, seed=99, shield=shield)  # load the compiled kernels

    start = time.perf_counter()
    episodes = record_episodes(policy, args.episodes, cfg, args.num_envs, seed=0, shield=shield)
    rollout_s = time.perf_counter() - start
    columns, bounds = episodes_to_columns(episodes, 0)
    entry = store.write_file("bench", columns, bounds)
    store.publish("bench", [entry], [], {}, {"policy": "bench"}, "bench")
    total_s = time.perf_counter() - start
    rows = entry.rows
    print(f"collected {rows:,} transitions in {total_s:.1f} s: {rows / total_s:,.0f} transitions/s "
          f"(rollout alone {rows / rollout_s:,.0f}/s, writing {total_s - rollout_s:.1f} s)")

    bare = dict(columns)
    for name in ("traffic_dx", "traffic_y", "traffic_v"):
        bare[name] = (np.zeros(0, np.float32), np.zeros(rows + 1, np.int64))
    bare_entry = store.write_file("bench-bare", bare, bounds)
    print(f"bytes per transition: {entry.bytes / rows:.1f} with raw kinematics, "
          f"{bare_entry.bytes / rows:.1f} without (zstd)")

    start = time.perf_counter()
    cols = store.read_arrays("bench@v1", ("episode_id", "state", "next_state", "action"))
    windows = SequenceWindows.build(cols["episode_id"], cols["state"], cols["next_state"], cols["action"],
                                    history=10, horizon=5)
    load_s = time.perf_counter() - start
    batch = windows.get(np.arange(min(len(windows), 4096)))
    print(f"loaded {rows:,} transitions into {len(windows):,} windows (h=10, k=5) in {load_s:.2f} s; "
          f"a 4096-window batch is {batch.states.nbytes / 1e6:.1f} MB of states")
    if not args.store:
        shutil.rmtree(root, ignore_errors=True)



if __name__ == "__main__":
    main()
