"""``evaluate``: trained agents (or the rule baseline) over a grid of traffic densities.

Per density the report gives episodes, collisions, the collision rate with a 95 % Wilson interval, the
rate of collisions the ego was responsible for by RSS (and every collision's class), mean speed and
return with intervals, shield overrides, lane changes and the episodic cost, as ``evaluation.csv``,
``evaluation.md`` and the grouped bar chart ``collisions.png`` (the paper's Fig. 5); the safety-speed
Pareto front of the policies is ``pareto.png`` and ``pareto.md`` (:mod:`safelane.training.pareto`).
The handcrafted shield of ``handcrafted`` agents stays active: it is a runtime shield, so it is part of
the policy being evaluated.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np

from safelane.core.errors import ConfigError
from safelane.core.fileio import write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config, flatten
from safelane.core.progress import progress_bar
from safelane.core.rundirs import claim_run_dir
from safelane.rl.agent.evaluation import EpisodeRecord, overall, run_episodes
from safelane.rl.agent.qnet import N_PARAMS
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.rl.agent.trainer import SHIELDED_VARIANTS
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import GreedyQPolicy, Policy, RulePolicy

from .backend import (
    DEFAULT_EPISODES_PER_SHARD,
    INLINE,
    BackendConfig,
    Shard,
    check_shard_size,
    map_shards,
    plan_shards,
)
from .checkpoint import CheckpointError, load_checkpoint
from .pareto import write_pareto
from .plots import collision_bars
from .train_agent import CHECKPOINT_STEM, TrainAgentConfig


@dataclass(frozen=True)
class EvaluateConfig:
    """How policies are evaluated."""

    episodes: int = 3000
    """Episodes per policy in total, split evenly over the traffic densities."""
    traffic: tuple[int, ...] = (5, 10, 15, 20, 25)
    """Traffic vehicle counts to evaluate at (each episode has exactly that many)."""
    seed: int = 0
    """Episode b at a density is seeded seed + b (the same traffic for every policy)."""
    num_envs: int = 256
    """Environments per batch (per shard)."""
    episodes_per_shard: int = DEFAULT_EPISODES_PER_SHARD
    """Episodes per shard of each density: shard i's environments are seeded ``seed + i x num_envs
    + b``. The rows depend on this, not on the backend or the number of workers."""

    def __post_init__(self) -> None:
        check_shard_size(self.episodes_per_shard)
        if self.episodes < len(self.traffic) or self.episodes <= 0:
            raise ConfigError(f"episodes must be >= the number of densities ({len(self.traffic)}), "
                              f"got {self.episodes}")
        if not self.traffic or min(self.traffic) < 0:
            raise ConfigError("traffic needs non-negative vehicle counts")
        if self.num_envs < 1:
            raise ConfigError(f"num_envs must be >= 1, got {self.num_envs}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")


@dataclass(frozen=True)
class NamedPolicy:
    """A policy to evaluate, with its shield and the highway it was trained on."""

    name: str
    policy: Policy
    shielded: bool
    highway: HighwayConfig


def load_agents(run_dir: Path) -> list[NamedPolicy]:
    """The greedy policies of every agent of a train-agent run (final checkpoint)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"agent run {run_dir} is not a directory")
    cfg = TrainAgentConfig.read(run_dir)
    arrays, _ = load_checkpoint(run_dir, CHECKPOINT_STEM)

    theta = arrays.get("agents.theta")
    if theta is None or theta.shape != (cfg.num_seeds, N_PARAMS) or theta.dtype != np.float32:
        shape = None if theta is None else list(theta.shape)
        raise CheckpointError(f"checkpoint of {run_dir} has wrong shapes: agents.theta is {shape}, "
                              f"expected {[cfg.num_seeds, N_PARAMS]}")
    return [NamedPolicy(f"{spec.variant}/seed{spec.seed}", GreedyQPolicy(theta[i]),
                        spec.variant in SHIELDED_VARIANTS, cfg.highway) for i, spec in enumerate(cfg.specs())]


def evaluate(policies: list[NamedPolicy], cfg: EvaluateConfig, progress: bool = True,
             backend: BackendConfig = INLINE) -> list[dict]:
    """One row per (policy, density).

    Each density's episodes are cut into fixed shards (:func:`~safelane.training.backend.plan_shards`)
    run inline or on Ray workers; a row merges its shards' episodes in shard order, so the rows are
    the same for every backend and number of workers.
    """
    per_density = cfg.episodes // len(cfg.traffic)
    shards = plan_shards(per_density, cfg.episodes_per_shard, cfg.num_envs, cfg.seed)
    tasks = [EvalTask(p, n, shard) for p in range(len(policies)) for n in cfg.traffic for shard in shards]
    bar = progress_bar(per_density * len(cfg.traffic) * len(policies), "evaluate", "ep",
                       disable=not progress, leave=False)
    inline = backend.backend == "inline"
    setup = partial(_Evaluator, policies, cfg.num_envs, (lambda _: bar.update(1)) if inline else None)
    on_result = None if inline else lambda i, records: bar.update(len(records))
    results = map_shards(backend, setup, evaluate_shard, tasks, on_result)
    bar.close()
    merged: dict[tuple[int, int], list[EpisodeRecord]] = {}
    for task, records in zip(tasks, results, strict=True):
        merged.setdefault((task.policy, task.traffic), []).extend(records)
    rows = []
    for (p, n), records in merged.items():
        named = policies[p]
        stats = overall(records)
        rows.append({"policy": named.name, "traffic": n, "shield": named.shielded,
                     **{k: v for k, v in stats.to_dict().items() if k != "label"}})
    return rows


@dataclass(frozen=True)
class EvalTask:
    """One shard of one policy's episodes at one density."""

    policy: int
    """Index of the policy."""
    traffic: int
    """Traffic vehicles of every episode."""
    shard: Shard
    """Which of the density's episodes."""


class _Evaluator:
    """A worker's state for evaluation: the policies to evaluate."""

    def __init__(self, policies: list[NamedPolicy], num_envs: int,
                 on_episode: Callable[[EpisodeRecord], None] | None = None) -> None:
        self.policies, self.num_envs, self.on_episode = policies, num_envs, on_episode


def evaluate_shard(ev: _Evaluator, task: EvalTask) -> list[EpisodeRecord]:
    """The episodes of one shard (the handcrafted shield active for shielded policies)."""
    named = ev.policies[task.policy]
    n = task.traffic
    highway = replace(named.highway, traffic=replace(named.highway.traffic, count_min=n, count_max=n))
    shield = HandcraftedSafety(highway, penalty=0.0) if named.shielded else None
    return run_episodes(named.policy, task.shard.episodes, highway, ev.num_envs, task.shard.seed,
                        on_episode=ev.on_episode, shield=shield).episodes


def write_report(rows: list[dict], out_dir: Path, cfg: EvaluateConfig) -> None:
    """evaluation.csv, evaluation.md and collisions.png in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows({k: _csv_cell(v) for k, v in r.items()} for r in rows)
    write_text_atomic(out_dir / "evaluation.csv", buf.getvalue())
    write_text_atomic(out_dir / "evaluation.md", markdown_table(rows, cfg))
    collision_bars(rows, out_dir / "collisions.png",
                   title=f"Collision rate per density ({cfg.episodes // len(cfg.traffic)} episodes each)")
    write_pareto(rows, out_dir)


def _csv_cell(value):
    """A CSV cell: an interval as ``lo;hi``, the cause counts as ``cause=n;...``."""
    if isinstance(value, list | tuple):
        return ";".join(f"{v:.4f}" for v in value)
    if isinstance(value, dict):
        return ";".join(f"{k}={v}" for k, v in value.items())
    return value


def markdown_table(rows: list[dict], cfg: EvaluateConfig) -> str:
    """The report as a Markdown table, with a note on the shield."""
    lines = [f"Evaluation: {cfg.episodes // len(cfg.traffic)} episodes per density, seeds {cfg.seed}+, "
             "greedy policies.", "",
             "| policy | traffic | episodes | collisions | rate [95 % CI] | ego responsible [95 % CI] "
             "| causes | speed m/s | overrides/ep | lane changes/ep | cost/ep | return |",
             "|---|---:|---:|---:|---|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lo, hi = r["collision_ci95"]
        rlo, rhi = r["responsible_ci95"]
        causes = ", ".join(f"{k} {v}" for k, v in r["collision_causes"].items() if v) or "-"
        lines.append(f"| {r['policy']} | {r['traffic']} | {r['episodes']} | {r['collisions']} | "
                     f"{r['collision_rate']:.3f} [{lo:.3f}, {hi:.3f}] | "
                     f"{r['responsible_rate']:.3f} [{rlo:.3f}, {rhi:.3f}] | {causes} | "
                     f"{r['mean_speed_mps']:.2f} | "
                     f"{r['overrides_per_episode']:.2f} | {r['lane_changes_per_episode']:.2f} | "
                     f"{r['cost_per_episode']:.2f} | {r['mean_return']:.1f} |")
    lines += ["", "Intervals are over the episodes of one policy (Wilson for rates). `ego responsible`: "
                  "collisions the ego was responsible for by RSS (docs/simulator.md); causes: "
                  "ego_rear_end, ego_lane_change, cut_in, rear_ended."]
    if any(r["shield"] for r in rows):
        lines += ["", "The handcrafted shield was active for the safe variants (a runtime shield: it "
                      "replaces unsafe actions at execution time, so `overrides/ep` counts them)."]
    return "\n".join(lines) + "\n"


def rule_policy(highway: HighwayConfig | None = None) -> NamedPolicy:
    """The scripted ``rule`` baseline as a policy to evaluate."""
    highway = highway if highway is not None else HighwayConfig()
    return NamedPolicy("rule", RulePolicy(highway), False, highway)


@dataclass(frozen=True)
class EvaluateOptions:
    """Options of ``safelane evaluate``."""

    agent: tuple[str, ...] = ()
    """train-agent run directories (every seed in each is evaluated; repeat to compare runs)."""
    policy: Literal["agent", "rule"] = "agent"
    """``rule`` adds the scripted baseline (alone, or beside the agent runs)."""
    out: str | None = None
    """Report directory (default AGENT/eval, or runs/eval-rule)."""
    evaluation: EvaluateConfig = flatten(default_factory=EvaluateConfig)
    """The density grid and episodes."""
    scale_out: BackendConfig = flatten(default_factory=BackendConfig)
    """Where the shards run (the rows are the same for every choice)."""


@dataclass(frozen=True)
class EvaluateResult:
    """The rows of an evaluation and where its report is."""

    rows: list[dict]
    """One row per policy and density."""
    out: str
    """The report directory."""


def run_command(options: EvaluateOptions, session: Session) -> EvaluateResult:
    """``safelane evaluate``: evaluate, write the report and the effective options."""
    policies = [p for run in options.agent for p in load_agents(Path(run))]
    if options.policy == "rule":
        policies.append(rule_policy())
    if not policies:
        raise ConfigError("agent is required (a train-agent run directory), or use policy 'rule'")
    default_out = Path(options.agent[0]) / "eval" if options.agent else Path("runs/eval-rule")
    with claim_run_dir(Path(options.out) if options.out else default_out, "evaluate", "out") as out:
        return _evaluate_into(out, policies, options, session)


def _evaluate_into(out: Path, policies: list[NamedPolicy], options: EvaluateOptions, session: Session
                   ) -> EvaluateResult:
    """Evaluate ``policies`` and write the report into the claimed directory ``out``."""
    cfg = options.evaluation
    per_density = cfg.episodes // len(cfg.traffic)
    if per_density * len(cfg.traffic) != cfg.episodes:
        session.log(f"note: {cfg.episodes} episodes over {len(cfg.traffic)} densities: {per_density} per "
                    f"density, {per_density * len(cfg.traffic)} in all")
    rows = evaluate(policies, options.evaluation, progress=session.progress, backend=options.scale_out)
    write_report(rows, out, options.evaluation)
    write_text_atomic(out / OPTIONS_FILE, dump_config(options))
    return EvaluateResult(rows, str(out))


def render(result: EvaluateResult, options: EvaluateOptions) -> str:
    """The per-density table and where the report is."""
    out = result.out
    return (markdown_table(result.rows, options.evaluation)
            + f"report: {out}/evaluation.md, {out}/evaluation.csv, {out}/collisions.png, "
              f"{out}/pareto.md, {out}/pareto.png")


COMMAND = Command(
    config=EvaluateOptions, run=run_command, render=render, to_json=lambda result: result.rows,
    description="Evaluate the greedy policies of a train-agent run (every seed in it), or the scripted "
                "rule baseline, over a grid of traffic densities. Writes evaluation.csv, evaluation.md, "
                "collisions.png, the safety-speed Pareto front (pareto.md, pareto.csv, pareto.png) "
                "and config.yaml. The handcrafted shield stays active for handcrafted "
                "agents (it is a runtime shield).",
)
"""``safelane evaluate``."""
