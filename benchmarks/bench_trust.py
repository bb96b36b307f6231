"""What the plug-in contract costs: copies handed to user code, checked results, stdout redirected.

Measures, median of repeated runs (interleaved A B A B):

- ``guarded`` around a policy's ``act(obs, states)`` against calling it bare, at 8 / 64 / 256
  environments (the copies of two ``(B, 20)`` arrays, the conversion, the stdout redirect);
- ``HighwaySim.copy()`` (what a user's risk source is handed inside a rollout) at 8 / 64 / 256;
- a whole ``evaluate``-style rollout of a trivial user policy through :class:`CheckedPolicy` against
  the same policy unguarded (steps per second and their ratio).

Usage: ``python benchmarks/bench_trust.py [--repeats 7]``; results go to benchmarks/RESULTS.md by hand.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from safelane.core.plugins import guarded
from safelane.rl.agent.evaluation import run_episodes
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.sim import HighwaySim
from safelane.training.runtime.user_code import CheckedPolicy


class Fast:
    """A user policy that costs nothing of its own: always accelerate."""

    def act(self, obs, states):
        return np.ones(len(obs), dtype=np.int64)


def per_call_us(fn, calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def call_costs(repeats: int) -> dict:
    out = {}
    policy = Fast()
    for n in (8, 64, 256):
        obs, states = np.zeros((n, 20), np.float32), np.zeros((n, 20))
        bare, checked = [], []
        def plain(o=obs, s=states):
            return np.asarray(policy.act(o, s))

        def through_guard(o=obs, s=states):
            return guarded("p", policy.act, o, s, convert=np.asarray)

        for _ in range(repeats):
            bare.append(per_call_us(plain, 2000))
            checked.append(per_call_us(through_guard, 2000))
        sim = HighwaySim(n, HighwayConfig())
        sim.reset(seeds=list(range(n)))
        copies = [per_call_us(sim.copy, 500) for _ in range(repeats)]
        out[n] = {"bare_us": statistics.median(bare), "guarded_us": statistics.median(checked),
                  "sim_copy_us": statistics.median(copies)}
    return out


def rollout_rates(repeats: int, episodes: int = 256) -> dict:
    highway = HighwayConfig()
    plain, checked = Fast(), CheckedPolicy("plugs:Fast", Fast())
    rates: dict[str, list[float]] = {"bare": [], "checked": []}
    run_episodes(plain, 64, highway, num_envs=64, seed=0)            # compile the kernels first
    for _ in range(repeats):
        for name, policy in (("bare", plain), ("checked", checked)):
            start = time.perf_counter()
            result = run_episodes(policy, episodes, highway, num_envs=64, seed=0)
            rates[name].append(result.env_steps / (time.perf_counter() - start))
    med = {k: statistics.median(v) for k, v in rates.items()}
    return {"steps_per_s": med, "checked_over_bare": med["checked"] / med["bare"],
            "range": {k: [min(v), max(v)] for k, v in rates.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    print(json.dumps({"calls": call_costs(args.repeats), "rollout": rollout_rates(args.repeats)}, indent=1))


if __name__ == "__main__":
    main()
