"""Do the exports deploy? Behaviour cloning by d3rlpy on rule-policy data, driven back in the env.

    python benchmarks/offline_bc.py --out runs/offline-bc [--episodes 500] [--bc-steps 20000] [--bc-seeds 3]

The pipeline a user of an offline-RL library runs, each step through safelane's own command line:
``collect --policy rule`` publishes a version (training seeds 0 .. episodes-1), ``datasets export
--format d4rl-hdf5`` and ``--format minari`` write it out, d3rlpy's ``DiscreteBC`` learns the actions
from the D4RL file's ``observations`` (what the env's agent sees), and the cloned policy then drives

- the batched simulator on ``--eval-episodes`` unseen seeds (from 5,000,000), beside the rule policy
  on the same seeds (safelane's ``run_episodes``: returns with a 95 % interval, collision rates with
  Wilson intervals), and
- the env that ``minari.load_dataset(...).recover_environment()`` rebuilds from the Minari export,
  through the plain gymnasium API (``--gym-episodes`` episodes on the same unseen seeds).

The verdict is the issue's: the cloned policy's return within 10 % of the rule's, and collision-rate
intervals that overlap. d3rlpy pins ``gymnasium==1.0.0``; it runs on ours, so ``make`` installs it
without its dependencies (see the Makefile).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EVAL_SEED = 5_000_000
"""First seed of the evaluation episodes (the data's seeds are 0 .. episodes-1)."""


def cli(*args: str) -> str:
    """Run ``cli.py ARGS`` as a user would; its stdout."""
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True,
                       check=False)
    if r.returncode:
        raise SystemExit(f"cli.py {' '.join(args)} failed: {r.stderr.strip()}")
    return r.stdout.strip()


def clone(d4rl_file: Path, steps: int, seed: int, beta: float = 0.5):
    """d3rlpy's DiscreteBC fitted on the D4RL export's observations and actions; and its train time [s]."""
    import logging

    import d3rlpy
    import h5py

    logging.getLogger("d3rlpy").setLevel(logging.WARNING)
    with h5py.File(d4rl_file) as f:
        data = {k: f[k][:] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
        action_size = int(f.attrs["action_size"])  # the file's action space: data need not hold every action
    dataset = d3rlpy.dataset.MDPDataset(
        observations=data["observations"], actions=data["actions"].astype(np.int64), rewards=data["rewards"],
        terminals=data["terminals"], timeouts=data["timeouts"], action_size=action_size,
        action_space=d3rlpy.constants.ActionSpace.DISCRETE)
    d3rlpy.seed(seed)
    bc = d3rlpy.algos.DiscreteBCConfig(batch_size=256, learning_rate=1e-3, beta=beta).create(device="cpu")
    start = time.perf_counter()
    bc.fit(dataset, n_steps=steps, n_steps_per_epoch=steps, show_progress=False,
           logger_adapter=d3rlpy.logging.NoopAdapterFactory(), save_interval=steps + 1)
    return bc, time.perf_counter() - start


class Cloned:
    """The cloned policy as a safelane policy (``act(obs, states)``): its greedy action per observation."""

    def __init__(self, bc) -> None:
        self.bc = bc

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """The cloned actions of a batch of normalized observations."""
        return self.bc.predict(np.asarray(obs, dtype=np.float32)).astype(np.int64)


def simulate(policy, episodes: int) -> dict:
    """The policy on the batched simulator, ``episodes`` unseen seeds: return, collisions, speed."""
    from safelane.rl.agent.evaluation import overall, run_episodes
    from safelane.rl.highway.config import HighwayConfig

    s = overall(run_episodes(policy, episodes, HighwayConfig(), num_envs=min(episodes, 100),
                             seed=EVAL_SEED).episodes)
    return {"episodes": s.episodes, "mean_return": s.mean_return, "return_ci95": list(s.mean_return_ci95),
            "collision_rate": s.collision_rate, "collision_ci95": list(s.collision_ci95),
            "mean_speed_mps": s.mean_speed_mps}


def in_recovered_env(minari_root: Path, dataset_id: str, bc, episodes: int) -> dict:
    """The cloned policy in the env the Minari export recovers, one gymnasium episode per seed."""
    os.environ["MINARI_DATASETS_PATH"] = str(minari_root)
    import minari

    env = minari.load_dataset(dataset_id).recover_environment()
    returns, collisions = [], 0
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        total, done = 0.0, False
        while not done:
            action = int(bc.predict(obs[None].astype(np.float32))[0])
            obs, reward, terminated, truncated, info = env.step(action)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
        collisions += bool(info["collision"])
    return {"env": env.spec.id, "episodes": episodes, "mean_return": float(np.mean(returns)),
            "collision_rate": collisions / episodes}


def verdict(rule: dict, bc: dict) -> dict:
    """Within 10 % of the rule's return, and overlapping collision-rate intervals."""
    floor = rule["mean_return"] - 0.1 * abs(rule["mean_return"])
    lo_r, hi_r = rule["collision_ci95"]
    lo_b, hi_b = bc["collision_ci95"]
    return {"return_floor": floor, "return_within_10pct": bc["mean_return"] >= floor,
            "collision_intervals_overlap": lo_b <= hi_r and lo_r <= hi_b}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path, help="working directory (store, exports, JSON)")
    parser.add_argument("--episodes", type=int, default=500, help="rule-policy episodes to clone")
    parser.add_argument("--bc-steps", type=int, default=20000, help="gradient steps of DiscreteBC")
    parser.add_argument("--bc-seeds", type=int, default=3, help="independent clones (seeds 0..N-1)")
    parser.add_argument("--beta", type=float, default=0.5, help="DiscreteBC's logit penalty (its default)")
    parser.add_argument("--eval-episodes", type=int, default=200, help="unseen seeds on the simulator")
    parser.add_argument("--gym-episodes", type=int, default=30, help="unseen seeds in the recovered env")
    args = parser.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    store = out / "store"
    ident = cli("collect", "--policy", "rule", "--episodes", str(args.episodes), "--dataset", "rules",
                "--seed", "0", "--store", str(store), "--no-progress").splitlines()[-1]
    cli("datasets", "export", ident, "--format", "d4rl-hdf5", "--out", str(out / "rules.hdf5"), "--store",
        str(store))
    cli("datasets", "export", ident, "--format", "minari", "--out", str(out / "minari"), "--store",
        str(store))
    from safelane.datasets.exports import minari_id
    from safelane.rl.highway.config import HighwayConfig
    from safelane.rl.highway.policies import RulePolicy

    report = {"dataset": ident, "episodes": args.episodes, "bc_steps": args.bc_steps,
              "rule": simulate(RulePolicy(HighwayConfig()), args.eval_episodes), "clones": []}
    print(f"rule policy: return {report['rule']['mean_return']:.1f}, collision rate "
          f"{report['rule']['collision_rate']:.3f} on {args.eval_episodes} unseen seeds", flush=True)
    for seed in range(args.bc_seeds):
        bc, train_s = clone(out / "rules.hdf5", args.bc_steps, seed, args.beta)
        row = {"seed": seed, "train_s": train_s, **simulate(Cloned(bc), args.eval_episodes)}
        row |= verdict(report["rule"], row)
        row["recovered_env"] = in_recovered_env(out / "minari", minari_id(ident), bc, args.gym_episodes)
        report["clones"].append(row)
        print(f"clone {seed}: return {row['mean_return']:.1f} [{row['return_ci95'][0]:.1f}, "
              f"{row['return_ci95'][1]:.1f}], collision rate {row['collision_rate']:.3f} "
              f"[{row['collision_ci95'][0]:.3f}, {row['collision_ci95'][1]:.3f}]; within 10 %: "
              f"{row['return_within_10pct']}, intervals overlap: {row['collision_intervals_overlap']}; "
              f"recovered env: return {row['recovered_env']['mean_return']:.1f} "
              f"({train_s:.0f} s of training)", flush=True)
    (out / "offline_bc.json").write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
