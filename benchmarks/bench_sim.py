"""Simulator throughput: safelane's highway vs highway-env's highway-fast-v0, in one run.

Measures env-steps/s (median of --repeats runs, resets included, random actions) for the gymnasium
single env and for the batched vector env at several batch sizes, then highway-fast-v0 with 3 lanes
and 10 vehicles through the same gymnasium API. Peak memory of 1024 envs is measured in a fresh
subprocess (whole-process peak RSS, so it includes Python, numpy, numba and gymnasium). The
calibration section rolls the random and rule policies out at fixed traffic counts.

    python benchmarks/bench_sim.py [--quick] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import replace

import gymnasium as gym
import numpy as np

import safelane.rl.highway.env  # noqa: F401  (registers safelane/Highway-v0)
from safelane.rl.agent.evaluation import run_episodes
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import make_policy


def single_env_rate(steps: int) -> float:
    env = gym.make("safelane/Highway-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 8, steps).tolist()
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - start)


def vector_env_rate(num_envs: int, batch_steps: int) -> float:
    envs = gym.make_vec("safelane/Highway-v0", num_envs=num_envs, vectorization_mode="vector_entry_point")
    envs.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 8, (batch_steps, num_envs))
    envs.step(actions[0])  # compile / warm up
    start = time.perf_counter()
    for a in actions:
        envs.step(a)
    return batch_steps * num_envs / (time.perf_counter() - start)


def highway_env_rate(steps: int) -> float | None:
    try:
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gym.make("highway-fast-v0", config={"lanes_count": 3, "vehicles_count": 10})
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - start)


def peak_rss_mb_1024() -> float:
    code = ("import gymnasium as gym, numpy as np, resource, safelane.rl.highway.env\n"
            "e = gym.make_vec('safelane/Highway-v0', num_envs=1024,\n"
            "                 vectorization_mode='vector_entry_point')\n"
            "e.reset(seed=0)\n"
            "for a in np.random.default_rng(0).integers(0, 8, (300, 1024)): e.step(a)\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def baseline_rss_mb() -> float:
    code = ("import gymnasium, numpy, numba, resource, safelane.rl.highway.kernel\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def calibration(episodes: int, densities: list[int]) -> dict:
    rows = {}
    for policy in ("random", "rule"):
        for n in densities:
            cfg = HighwayConfig()
            cfg = replace(cfg, traffic=replace(cfg.traffic, count_min=n, count_max=n))
            res = run_episodes(make_policy(policy, cfg, seed=0), episodes, cfg, num_envs=256, seed=0)
            k = sum(r.collided for r in res.episodes)
            from safelane.rl.agent.evaluation import wilson_interval

            lo, hi = wilson_interval(k, episodes)
            steps = sum(r.steps for r in res.episodes)
            speed = sum(r.mean_speed_mps * r.steps for r in res.episodes) / steps
            rows[f"{policy}/{n}"] = {"episodes": episodes, "collisions": k, "rate": k / episodes,
                                     "ci95": [lo, hi], "mean_speed_mps": speed}
    return rows


def median_of(fn, repeats: int, *args) -> tuple[float, list[float]]:
    runs = [fn(*args) for _ in range(repeats)]
    return statistics.median(runs), runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny budgets (smoke run)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args()
    repeats = 1 if args.quick else args.repeats
    single_steps, batch_steps, peer_steps = (2000, 20, 20) if args.quick else (40000, 300, 150)

    vector_env_rate(1024, 2)  # compile the kernels before timing anything
    results: dict = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                 "python": platform.python_version(), "numba_threads": None}}
    import numba

    results["machine"]["numba_threads"] = numba.get_num_threads()
    med, runs = median_of(single_env_rate, repeats, single_steps)
    results["safelane_single"] = {"median": med, "runs": runs}
    print(f"safelane single env (gymnasium.make): {med:12,.0f} env-steps/s")
    for n in (1, 64, 1024):
        med, runs = median_of(vector_env_rate, repeats, n, batch_steps if n > 1 else single_steps)
        results[f"safelane_vec_{n}"] = {"median": med, "runs": runs}
        print(f"safelane vector env, num_envs={n:5d}:   {med:12,.0f} env-steps/s")
    med, runs = median_of(highway_env_rate, repeats, peer_steps)
    if med is not None:
        results["highway_fast_v0"] = {"median": med, "runs": runs}
        print(f"highway-env highway-fast-v0 (3 lanes, 10 vehicles): {med:10,.1f} env-steps/s")
        for key in ("safelane_single", "safelane_vec_1024"):
            print(f"  ratio {key} / highway-fast-v0: {results[key]['median'] / med:,.0f}x")
    else:
        print("highway-env not installed (pip install -e '.[bench]'): peer skipped")
    results["peak_rss_mb_1024"] = peak_rss_mb_1024()
    results["baseline_rss_mb"] = baseline_rss_mb()
    print(f"peak RSS, 1024 envs x 300 steps: {results['peak_rss_mb_1024']:.0f} MB "
          f"(imports alone: {results['baseline_rss_mb']:.0f} MB)")
    episodes = 64 if args.quick else 1000
    results["calibration"] = calibration(episodes, [5, 10, 15, 20, 25])
    print(f"calibration ({episodes} episodes per cell): collision rate [95% Wilson CI], mean speed")
    for key, row in results["calibration"].items():
        lo, hi = row["ci95"]
        print(f"  {key:>10}: {row['rate']:.3f} [{lo:.3f}, {hi:.3f}]  {row['mean_speed_mps']:.1f} m/s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    main()
