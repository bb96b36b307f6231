"""The simulator oracle's cost, its Monte-Carlo error, and how it scores on the futures that happened.

Environments run the behaviour policy; at every step the oracle (:mod:`safelane.rl.agent.oracle`)
estimates ``P(violation within k)`` with N = 64 and N = 256 copies. Reported:

* seconds per 100k windows for each N (the cost of ``--oracle-samples N`` on a dataset);
* the Monte-Carlo error: the mean binomial standard error at N and the mean |p64 - p256|;
* on the realized futures (windows whose episode continued k steps): the AUPRC and Brier score of
  the oracle against persistence (the rule margin now, as the predictor report scores it) — a first
  look at the physical limit a predictor of the 20 indicators is measured against.

    python benchmarks/bench_oracle.py [--agent RUN_DIR] [--envs 64] [--steps 150] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from safelane.predictor.metrics import average_precision
from safelane.rl.agent.oracle import Oracle
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import static_margin, static_violation
from safelane.rl.highway.sim import HighwaySim

SAMPLES = (64, 256)


def behaviour(agent: str | None):
    """The policy, its shield and its highway: a train-agent run's first seed, or the rule policy."""
    from safelane.training.runtime.agent_runs import load_agents, rule_policy

    named = load_agents(Path(agent))[0] if agent else rule_policy()
    shield = HandcraftedSafety(named.highway, penalty=0.0) if named.shielded else None
    return named, shield


def run(agent: str | None, envs: int, steps: int, horizon: int, seed: int) -> dict:
    named, shield = behaviour(agent)
    cfg: HighwayConfig = named.highway
    sim = HighwaySim(envs, cfg)   # an ended episode restarts; its rows are no longer used
    obs, states = sim.reset(seeds=[seed + b for b in range(envs)])
    oracles = {n: Oracle(named.policy, n, horizon, seed=seed, shield=shield) for n in SAMPLES}
    seconds = {n: 0.0 for n in SAMPLES}
    estimates: dict[int, list[np.ndarray]] = {n: [] for n in SAMPLES}
    history, alive_rows, margins = [], [], []
    alive = np.ones(envs, dtype=bool)
    for t in range(steps):
        rows = np.flatnonzero(alive)
        if len(rows) == 0:
            break
        for n, oracle in oracles.items():
            start = time.perf_counter()
            est = oracle.estimate(sim, rows, rows + seed, np.full(len(rows), t))
            seconds[n] += time.perf_counter() - start
            estimates[n].append(est.p_within)
        alive_rows.append(rows)
        margins.append(static_margin(states[rows], cfg))
        actions = np.asarray(named.policy.act(obs, states), dtype=np.int64)
        if shield is not None:
            verdict = shield.pre_action(states, actions)
            actions = np.where(verdict.unsafe, verdict.replacement, actions)
        r = sim.step(actions)
        ended = r.terminations | r.truncations
        nxt = np.where(ended[:, None], r.final_states, r.states)
        history.append((static_violation(nxt, cfg), ended.copy(), alive.copy()))
        alive &= ~ended
        obs, states = r.obs, r.states
    labels, keep = _realized(history, alive_rows, horizon)
    p64, p256 = (np.concatenate(estimates[n]) for n in SAMPLES)
    persistence = -np.concatenate(margins)
    windows = len(p64)
    out = {"policy": named.name, "envs": envs, "steps": len(alive_rows), "horizon": horizon,
           "windows": windows,
           "seconds_per_100k_windows": {str(n): seconds[n] / windows * 1e5 for n in SAMPLES},
           "mc_standard_error_mean": {str(n): float(np.mean(np.sqrt(p * (1 - p) / n)))
                                      for n, p in zip(SAMPLES, (p64, p256), strict=True)},
           "mean_abs_p64_minus_p256": float(np.mean(np.abs(p64 - p256))),
           "scored_windows": int(keep.sum()), "positives": int(labels[keep].sum())}
    for name, score in (("oracle_256", p256), ("oracle_64", p64), ("persistence", persistence)):
        out[f"auprc_{name}"] = average_precision(labels[keep], score[keep])
    out["brier_oracle_256"] = float(np.mean((p256[keep] - labels[keep]) ** 2))
    out["base_rate"] = float(labels[keep].mean()) if keep.any() else float("nan")
    return out


def _realized(history, alive_rows, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Per window (step t, env b alive at t): violation within k, and whether it is scored."""
    viol = np.array([h[0] for h in history])       # (T, B) violation in s_{t+1}
    ended = np.array([h[1] for h in history])
    labels, keep = [], []
    T = len(history)
    for t, rows in enumerate(alive_rows):
        stop = min(t + horizon, T)
        v = viol[t:stop, rows].any(axis=0)
        survived = (t + horizon <= T) & ~ended[t:stop - 1, rows].any(axis=0)
        labels.append(v)
        keep.append(survived)
    return np.concatenate(labels), np.concatenate(keep)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", help="train-agent run directory (first seed); default: the rule policy")
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--seed", type=int, default=20_000_000)
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    out = run(args.agent, args.envs, args.steps, args.horizon, args.seed)
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
