"""Evaluate policies: collision rates per traffic density on fixed seeds, sharded over a backend."""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

from safelane.core.fileio import write_text_atomic
from safelane.core.progress import progress_bar
from safelane.rl.agent.evaluation import EpisodeRecord, overall, run_episodes
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.rl.highway.config import HighwayConfig
from safelane.training.reports.pareto import write_pareto
from safelane.training.reports.plots import collision_bars
from safelane.training.runtime.agent_runs import NamedPolicy
from safelane.training.runtime.backend import Shard, ShardProgress, map_shards, plan_shards
from safelane.training.runtime.configs import INLINE, BackendConfig, EvaluateConfig
from safelane.training.runtime.records import (
    EPISODES_FILE,
    EpisodeRow,
    EvaluationRow,
    write_episodes_csv,
)


def evaluate(policies: list[NamedPolicy], cfg: EvaluateConfig, progress: bool = True,
             backend: BackendConfig = INLINE, episodes: list[EpisodeRow] | None = None
             ) -> list[EvaluationRow]:
    """One row per (policy, density); with ``episodes``, every episode's row is appended to it too.

    Each density's episodes are cut into fixed shards (:func:`~safelane.training.runtime.backend.plan_shards`)
    run inline or on Ray workers; a row merges its shards' episodes in shard order, so the rows are
    the same for every backend and number of workers.
    """
    per_density = cfg.episodes // len(cfg.traffic)
    shards = plan_shards(per_density, cfg.episodes_per_shard, cfg.num_envs, cfg.seed)
    tasks = [EvalTask(p, n, shard) for p in range(len(policies)) for n in cfg.traffic for shard in shards]
    bar = progress_bar(per_density * len(cfg.traffic) * len(policies), "evaluate", "ep",
                       disable=not progress, leave=False)
    hooks = ShardProgress(on_episode=lambda _: bar.update(1),
                          on_shard=lambda _, records: bar.update(len(records)))
    results = map_shards(backend, partial(_Evaluator, policies, cfg.num_envs), evaluate_shard, tasks,
                         progress=hooks)
    bar.close()
    merged: dict[tuple[int, int], list[EpisodeRecord]] = {}
    for task, records in zip(tasks, results, strict=True):
        merged.setdefault((task.policy, task.traffic), []).extend(records)
    rows = []
    for (p, n), records in merged.items():
        named = policies[p]
        shielded = named.shielded if named.shield is None else named.shield != "none"
        rows.append(EvaluationRow.from_stats(named.name, n, shielded, overall(records)))
        if episodes is not None:
            episodes += [episode_row(named, r) for r in records]
    return rows


def episode_row(named: NamedPolicy, r: EpisodeRecord) -> EpisodeRow:
    """An episode of ``named`` as ``episodes.csv`` holds it (its name without the ``[SHIELD]`` suffix)."""
    name, _, shield = named.name.partition(" [")
    return EpisodeRow(name, shield.rstrip("]") if named.shield is not None else "", r.n_traffic, r.env_seed,
                      r.index, r.steps, r.collided, bool(r.collided and r.responsible), r.collision_cause,
                      r.mean_speed_mps, r.total_reward, r.overrides, r.cost)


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
    shield = runtime_shield(named, highway, min(ev.num_envs, task.shard.episodes), task.shard.seed)
    return run_episodes(named.policy, task.shard.episodes, highway, ev.num_envs, task.shard.seed,
                        on_episode=ev.on_episode, shield=shield).episodes


def runtime_shield(named: NamedPolicy, highway: HighwayConfig, num_envs: int, seed: int):
    """The policy's runtime shield: the named one, else the handcrafted shield of a shielded variant."""
    if named.shield is None:
        return HandcraftedSafety(highway, penalty=0.0) if named.shielded else None
    from safelane.shield.build import build_shield, parse_shield

    return build_shield(parse_shield(named.shield), highway, num_envs, named.horizon, named.policy, seed)


def write_report(rows: list[EvaluationRow], out_dir: Path, cfg: EvaluateConfig,
                 episodes: list[EpisodeRow] | None = None) -> None:
    """evaluation.csv, evaluation.md and collisions.png in ``out_dir``; with ``episodes``, episodes.csv."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if episodes is not None:
        write_episodes_csv(episodes, out_dir / EPISODES_FILE)
    buf = io.StringIO()
    records = [csv_record(r.to_dict()) for r in rows]
    writer = csv.DictWriter(buf, fieldnames=list(records[0]))
    writer.writeheader()
    writer.writerows(records)
    write_text_atomic(out_dir / "evaluation.csv", buf.getvalue())
    write_text_atomic(out_dir / "evaluation.md", markdown_table(rows, cfg))
    collision_bars(rows, out_dir / "collisions.png",
                   title=f"Collision rate per density ({cfg.episodes // len(cfg.traffic)} episodes each)")
    write_pareto(rows, out_dir)


def csv_record(record: dict) -> dict:
    """A row's CSV cells: each interval as two numeric columns, the cause counts as one text cell.

    An interval ``x_ci95`` becomes ``x_ci95_lo`` and ``x_ci95_hi`` (full precision); the cause counts
    ``cause=n;...``; every other field is as it is.

    >>> csv_record({"collision_rate": 0.1, "collision_ci95": [0.05, 0.2], "collision_causes": {"rear": 2}})
    {'collision_rate': 0.1, 'collision_ci95_lo': 0.05, 'collision_ci95_hi': 0.2, 'collision_causes': 'rear=2'}
    """
    out = {}
    for key, value in record.items():
        if isinstance(value, list | tuple):
            out[f"{key}_lo"], out[f"{key}_hi"] = value
        elif isinstance(value, dict):
            out[key] = ";".join(f"{k}={v}" for k, v in value.items())
        else:
            out[key] = value
    return out


def markdown_table(rows: list[EvaluationRow], cfg: EvaluateConfig) -> str:
    """The report as a Markdown table, with a note on the shield."""
    lines = [f"Evaluation: {cfg.episodes // len(cfg.traffic)} episodes per density, seeds {cfg.seed}+, "
             "greedy policies.", "",
             "| policy | traffic | episodes | collisions | rate [95 % CI] | ego responsible [95 % CI] "
             "| causes | speed m/s | overrides/ep | lane changes/ep | cost/ep | return |",
             "|---|---:|---:|---:|---|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lo, hi = r.collision_ci95
        rlo, rhi = r.responsible_ci95
        causes = ", ".join(f"{k} {v}" for k, v in r.collision_causes.items() if v) or "-"
        lines.append(f"| {r.policy} | {r.traffic} | {r.episodes} | {r.collisions} | "
                     f"{r.collision_rate:.3f} [{lo:.3f}, {hi:.3f}] | "
                     f"{r.responsible_rate:.3f} [{rlo:.3f}, {rhi:.3f}] | {causes} | "
                     f"{r.mean_speed_mps:.2f} | "
                     f"{r.overrides_per_episode:.2f} | {r.lane_changes_per_episode:.2f} | "
                     f"{r.cost_per_episode:.2f} | {r.mean_return:.1f} |")
    lines += ["", "Intervals are over the episodes of one policy (Wilson for rates). `ego responsible`: "
                  "collisions the ego was responsible for by RSS (docs/simulator.md); causes: "
                  "ego_rear_end, ego_lane_change, cut_in, rear_ended."]
    if any(r.shield for r in rows):
        lines += ["", "The handcrafted shield was active for the safe variants (a runtime shield: it "
                      "replaces unsafe actions at execution time, so `overrides/ep` counts them)."]
    return "\n".join(lines) + "\n"
