"""Where a lockstep step of the DDQN trainer goes: act, shields, simulator, storing, update, bookkeeping.

    NUMBA_NUM_THREADS=1 python benchmarks/profile_lockstep.py --agents 1 8 24 [--steps 3000]
        [--predictor runs/fit/predictor.safetensors]

For each agent count, a handcrafted trainer (``train-agent``'s defaults; ``both`` with ``--predictor``,
its learned module timed apart) runs 1,200 warm-up steps (past learning_starts), then ``--steps`` timed
steps with each part of :meth:`DDQNTrainer.step` wrapped in a timer; printed in microseconds per
lockstep step. ``shields`` and ``store`` include the learned module's pre- and post-action calls
(``learned`` is their share); ``other`` is the step's own bookkeeping (epsilon, masks, sums).
Also timed: one greedy evaluation of one agent (20 episodes, what ``--eval-every``
triggers) and one checkpoint's arrays and file (what ``--checkpoint-every-steps`` triggers).
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from safelane.core.provenance import blas_kernels, cpu_model
from safelane.rl.agent.config import AgentSpec, DDQNConfig, SafetyConfig
from safelane.rl.agent.trainer import DDQNTrainer
from safelane.rl.highway.config import HighwayConfig

PARTS = (("agents", "act", "act"), ("trainer", "_shield", "shields"), ("sim", "step", "simulator"),
         ("trainer", "_store", "store"), ("agents", "learn", "update"),
         ("trainer", "_finish_episodes", "finish"), ("trainer", "_due_evaluations", "due evals"))


def _timed(owner, name: str, label: str, acc: dict) -> None:
    inner = getattr(owner, name)

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        out = inner(*args, **kwargs)
        acc[label] += time.perf_counter() - start
        return out

    setattr(owner, name, wrapper)


def profile(n_agents: int, steps: int, predictor: str | None = None) -> dict[str, float]:
    """Microseconds per lockstep step of each part, and of one evaluation and one checkpoint."""
    from safetensors.numpy import save_file

    variant, extra = "handcrafted", None
    if predictor is not None:
        from safelane.training.runtime.configs import TrainAgentConfig
        from safelane.training.stages.agent import extra_modules

        variant = "both"
        extra, _ = extra_modules(TrainAgentConfig(safety="both", predictor=predictor, num_seeds=n_agents))
    trainer = DDQNTrainer([AgentSpec(s, variant) for s in range(n_agents)], HighwayConfig(),
                          DDQNConfig(), SafetyConfig(), episodes=10**9, eval_every=10**9, eval_episodes=20,
                          extra_modules=extra)
    trainer.counters["next_eval"][:] = np.iinfo(np.int64).max
    for _ in range(1200):
        trainer.step()
    acc: dict[str, float] = collections.defaultdict(float)
    owners = {"agents": trainer.agents, "trainer": trainer, "sim": trainer.sim}
    for owner, name, label in PARTS:
        _timed(owners[owner], name, label, acc)
    for module, _ in trainer.modules[1:]:  # the learned module's share of shields and store
        for name in ("pre_action", "post_action"):
            _timed(module, name, "learned", acc)
    start = time.perf_counter()
    for _ in range(steps):
        trainer.step()
    total = time.perf_counter() - start
    out = {label: acc[label] / steps * 1e6 for _, _, label in PARTS}
    if predictor is not None:
        out["learned"] = acc["learned"] / steps * 1e6
    out["other"] = (total - sum(v for k, v in acc.items() if k != "learned")) / steps * 1e6
    out["step"] = total / steps * 1e6
    start = time.perf_counter()
    trainer.evaluate(0)
    out["one evaluation (ms)"] = (time.perf_counter() - start) * 1e3
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        save_file(trainer.arrays(copy=False), str(Path(folder) / "c.safetensors"))
        out["one checkpoint (ms)"] = (time.perf_counter() - start) * 1e3
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[1, 8, 24])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--predictor", help="a predictor artifact: profile the both variant")
    parser.add_argument("--json")
    args = parser.parse_args()
    import numba

    print(f"{cpu_model()}; OpenBLAS kernels {blas_kernels()}; numba threads {numba.get_num_threads()}")
    results = {n: profile(n, args.steps, args.predictor) for n in args.agents}
    labels = list(next(iter(results.values())))
    print("| part (us per lockstep step) | " + " | ".join(f"{n} agents" for n in args.agents) + " |")
    print("|---|" + "---:|" * len(args.agents))
    for label in labels:
        print(f"| {label} | " + " | ".join(f"{results[n][label]:,.1f}" for n in args.agents) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
