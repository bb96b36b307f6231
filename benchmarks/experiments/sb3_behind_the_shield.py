"""An outside user's agent behind safelane's shields: a Stable-Baselines3 DQN, one policy, paired by episode.

Trains an SB3 DQN on ``safelane/Highway-v0`` (behind ``SafetyShield(env, penalty=10)``, as a user
would; fixed seed), saves it, then evaluates it with ``safelane evaluate --policy
sb3_behind_the_shield:Trained`` behind the handcrafted shield and behind the oracle and a learned risk
source (``--source``), every shield on the same episodes: with one policy ``shields.md`` pairs the
shields by episode (issue 42; benchmarks/RESULTS.md, "What an outside user reaches for")::

    python benchmarks/experiments/sb3_behind_the_shield.py --out runs/sb3 --steps 30000 --episodes 500 \\
        --shield handcrafted+oracle:8@0.3 handcrafted+risk:runs/per-action/predictor.onnx@0.3

The policy's own ``act(obs, states)`` is the SB3 model's greedy ``predict`` through ``safelane.as_policy``;
the oracle's copies roll it; ties are broken by its Q-values where the shield is built from Python
(``safelane.PredictiveShield(..., q_values=model)``), by none on the command line.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODEL_ENV = "SAFELANE_SB3_MODEL"
"""Where :class:`Trained` finds the saved model (set by this script for the evaluate it runs)."""


class Trained:
    """The saved SB3 DQN as a safelane policy (``act(obs, states)``), for ``--policy`` on the command line."""

    def __init__(self) -> None:
        from stable_baselines3 import DQN

        import safelane

        self.model = DQN.load(os.environ[MODEL_ENV], device="cpu")
        self.policy = safelane.as_policy(self.model, "sb3 DQN")

    def act(self, obs, states):
        return self.policy.act(obs, states)


def train(out: Path, steps: int, seed: int) -> Path:
    """An SB3 DQN trained behind the handcrafted shield with the trainer's penalty; its saved zip."""
    import gymnasium as gym
    from stable_baselines3 import DQN

    import safelane
    from safelane.shield.wrappers import TRAINING_PENALTY

    env = safelane.SafetyShield(gym.make(safelane.ENV_ID), penalty=TRAINING_PENALTY)
    model = DQN("MlpPolicy", env, learning_starts=1000, buffer_size=50_000, batch_size=64, train_freq=4,
                target_update_interval=1000, exploration_fraction=0.3, policy_kwargs={"net_arch": [100, 100]},
                seed=seed, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    print(f"trained {steps} steps in {time.perf_counter() - start:.0f} s")
    path = out / "dqn.zip"
    model.save(path)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shield", nargs="+", default=["handcrafted+oracle:8@0.3"],
                        help="shields compared with handcrafted")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    model = args.out / "dqn.zip"
    if not model.is_file():
        model = train(args.out, args.steps, args.seed)
    env = {**os.environ, MODEL_ENV: str(model.resolve()),
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}
    shields = [a for s in ["handcrafted", *args.shield] for a in ("--shield", s)]
    command = [sys.executable, str(ROOT / "cli.py"), "evaluate", "--policy", "sb3_behind_the_shield:Trained",
               *shields, "--episodes", str(args.episodes), "--out", str(args.out / "eval"), "--no-progress"]
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    print(f"evaluated in {time.perf_counter() - start:.0f} s")
    print((args.out / "eval" / "shields.md").read_text())


if __name__ == "__main__":
    main()
