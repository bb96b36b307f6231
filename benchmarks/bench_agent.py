"""DDQN training throughput: safelane's batched trainer vs stable-baselines3 DQN, in one run.

Both train the seed's network (20 -> 100 -> 100 -> 8, leaky ReLU, Adam 1e-3) with one gradient update
per environment step on mini-batches of 32 (safelane: 16 safe + 16 collision samples for the
handcrafted variant), on the same gymnasium env. Reported: env-steps/s (median of --repeats runs,
after a warm-up), the cost of 9 agents batched relative to one, and the update's floor on this
machine (the same matrix products, alone, in a compiled loop), and the constrained baseline's cost
(``lagrangian``: no shield, a PID multiplier and ``r - lambda * c`` in every sampled batch) relative
to ``handcrafted``.

    python benchmarks/bench_agent.py [--quick] [--json out.json] [--cases NAME ...]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import numba as nb
import numpy as np

from safelane.rl.agent import qnet
from safelane.rl.agent.config import AgentSpec, DDQNConfig, SafetyConfig
from safelane.rl.agent.ddqn import AgentBatch
from safelane.rl.agent.replay import RingBuffer
from safelane.rl.agent.trainer import DDQNTrainer
from safelane.rl.highway.config import HighwayConfig

WARMUP_STEPS = 1_200


def safelane_rate(n_agents: int, variant: str, steps: int) -> float:
    """Lockstep steps/s of a trainer with ``n_agents`` agents (= env-steps/s per agent)."""
    ddqn = DDQNConfig(learning_starts=1_000)
    trainer = DDQNTrainer([AgentSpec(s, variant) for s in range(n_agents)], HighwayConfig(), ddqn,
                          SafetyConfig(), episodes=10**9, eval_every=10**9, eval_episodes=1)
    trainer.counters["next_eval"][:] = np.iinfo(np.int64).max  # time training, not evaluation
    for _ in range(WARMUP_STEPS):
        trainer.step()
    start = time.perf_counter()
    for _ in range(steps):
        trainer.step()
    return steps / (time.perf_counter() - start)  # lockstep steps/s = env-steps/s per agent


def sb3_rate(steps: int) -> float | None:
    """SB3 DQN env-steps/s with the same network, batch and update ratio (None if not installed)."""
    try:
        import gymnasium as gym
        import torch
        from stable_baselines3 import DQN

        import safelane.rl.highway.env  # noqa: F401
    except ImportError:
        return None
    env = gym.make("safelane/Highway-v0")
    model = DQN("MlpPolicy", env, learning_starts=1_000, batch_size=32, train_freq=1, gradient_steps=1,
                buffer_size=100_000, target_update_interval=1_000, learning_rate=1e-3, gamma=0.9,
                policy_kwargs={"net_arch": [100, 100], "activation_fn": torch.nn.LeakyReLU},
                seed=0, device="cpu")
    model.learn(total_timesteps=WARMUP_STEPS)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


@nb.njit(cache=True)
def _matmul_floor(x64, x32, w1, w2, w3, d8, reps):
    """The update's matrix products alone: forward on 64 + 32 rows, backward on 32."""
    acc = 0.0
    for _ in range(reps):
        h = np.dot(x64, w1)
        h = np.dot(h, w2)
        acc += np.dot(h, w3)[0, 0]
        g = np.dot(x32, w1)
        g = np.dot(g, w2)
        acc += np.dot(g, w3)[0, 0]
        d2 = np.dot(d8, w3.T)
        acc += np.dot(h[:32].T, d8)[0, 0] + np.dot(h[:32].T, d2)[0, 0]
        d1 = np.dot(d2, w2.T)
        acc += np.dot(x32.T, d1)[0, 0]
    return acc


def update_costs(reps: int) -> dict:
    qnet.single_threaded_blas()
    rng = np.random.default_rng(0)
    f = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    args = (f(64, 20), f(32, 20), f(20, 100), f(100, 100), f(100, 8), f(32, 8))
    _matmul_floor(*args, 1)
    start = time.perf_counter()
    _matmul_floor(*args, reps)
    floor_us = (time.perf_counter() - start) / reps * 1e6
    out = {"matmul_floor_us": floor_us}
    for n in (1, 9):
        agents = AgentBatch(list(range(n)), DDQNConfig())
        main, coll = RingBuffer(n, 1000), RingBuffer(n, 1000)
        mask = np.ones(n, dtype=bool)
        for _ in range(500):
            o = rng.standard_normal((n, 20)).astype(np.float32)
            main.add(mask, o, rng.integers(0, 8, n), rng.standard_normal(n), o, np.zeros(n, bool))
            coll.add(mask, o, rng.integers(0, 8, n), -np.ones(n), o, np.ones(n, bool))
        agents.learn(mask, main, coll, mask)
        start = time.perf_counter()
        for _ in range(reps):
            agents.learn(mask, main, coll, mask)
        out[f"update_us_{n}_agents"] = (time.perf_counter() - start) / reps * 1e6
    return out


def median_of(fn, repeats, *args):
    runs = [fn(*args) for _ in range(repeats)]
    return (None if runs[0] is None else statistics.median(runs)), runs


CASES = {
    "safelane_handcrafted_1": (safelane_rate, (1, "handcrafted")),
    "safelane_none_1": (safelane_rate, (1, "none")),
    "safelane_lagrangian_1": (safelane_rate, (1, "lagrangian")),
    "safelane_handcrafted_9": (safelane_rate, (9, "handcrafted")),
    "sb3_dqn": (sb3_rate, ()),
}


def run_case(key: str, steps: int) -> float | None:
    """One measurement in a fresh process, so thread pools of one library never idle-spin beside
    another's (numba's OpenMP workers next to torch's cut SB3 to a few steps/s in one process)."""
    out = subprocess.run([sys.executable, __file__, "--case", key, "--steps", str(steps)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json")
    parser.add_argument("--case", choices=sorted(CASES), help=argparse.SUPPRESS)
    parser.add_argument("--steps", type=int, default=4_000)
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES),
                        help="measure only these cases (alternating, --repeats rounds)")
    args = parser.parse_args()
    if args.case:
        fn, fargs = CASES[args.case]
        print(json.dumps(fn(*fargs, args.steps)))
        return
    repeats = 1 if args.quick else args.repeats
    steps = 500 if args.quick else args.steps
    results = {"update": update_costs(200 if args.quick else 3_000)}
    u = results["update"]
    print(f"one update: {u['update_us_1_agents']:.0f} us (matrix products alone: "
          f"{u['matmul_floor_us']:.0f} us); 9 agents batched: {u['update_us_9_agents']:.0f} us")
    runs: dict[str, list] = {key: [] for key in args.cases}
    for _ in range(repeats):  # alternate the cases, so a noisy minute hits them all alike
        for key in args.cases:
            runs[key].append(run_case(key, steps))
    for key in args.cases:
        med = None if runs[key][0] is None else statistics.median(runs[key])
        results[key] = {"median": med, "runs": runs[key]}
        print(f"{key:>24}: " + ("not installed" if med is None else f"{med:10,.0f} env-steps/s (per agent)"))
    median = {key: results[key]["median"] for key in args.cases}
    one, nine, sb3 = (median.get(k) for k in ("safelane_handcrafted_1", "safelane_handcrafted_9", "sb3_dqn"))
    if sb3 and one:  # the ratio within each round (the two ran minutes apart at most), then its spread
        ratios = [a / b for a, b in zip(runs["safelane_handcrafted_1"], runs["sb3_dqn"], strict=True)]
        results["ratio_sb3_per_round"] = ratios
        print(f"safelane handcrafted / SB3 DQN: {statistics.median(ratios):.1f}x (median of the rounds' "
              f"ratios; range {min(ratios):.1f}-{max(ratios):.1f}x; ratio of the medians {one / sb3:.1f}x)")
    if one and nine:
        print(f"9 agents batched: {9 * nine:,.0f} env-steps/s in total; wall time of 9 vs 1 agent for the "
              f"same steps each: {one / nine:.2f}x")
    lag = median.get("safelane_lagrangian_1")
    if one and lag:
        ratios = [h / g for h, g in zip(runs["safelane_handcrafted_1"], runs["safelane_lagrangian_1"],
                                        strict=True)]
        print(f"training time of lagrangian vs handcrafted (same steps): {one / lag:.2f}x "
              f"(per round: {', '.join(f'{r:.2f}' for r in ratios)})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
