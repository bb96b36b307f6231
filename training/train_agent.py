"""``train-agent``: train DDQN agents (one or several seeds) and keep a resumable run directory.

A run directory holds ``config.json`` (the resolved run config, checked on resume), ``config.yaml``
(the effective options of the command, which ``--config`` replays), ``metrics.csv`` (one row per training
episode per agent), ``evals.csv`` (greedy evaluation every ``eval_every`` episodes on fixed seeds),
``learning_curve.png``, ``training.png`` (return, collisions, overrides, loss and epsilon over
training; figures also as PDF), ``tensorboard/`` with ``--logger tensorboard``, and a crash-safe
checkpoint (``checkpoint.json`` + ``checkpoint-N.safetensors``: networks, Adam moments, replay
buffers, simulator state, random streams and counters). ``--resume`` continues an interrupted run
exactly, or extends a finished one to more episodes.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import shutil
import time
import typing
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from safelane.core.errors import ConfigError
from safelane.core.failpoints import crash_point
from safelane.core.fileio import check_directory, write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config, flatten
from safelane.core.progress import progress_bar
from safelane.core.records import parse_record, read_json_file
from safelane.core.rundirs import claim_run_dir
from safelane.rl.agent.ddqn import DDQNConfig
from safelane.rl.agent.lagrangian import LagrangianConfig
from safelane.rl.agent.learned_safety import LearnedSafetyConfig
from safelane.rl.agent.trainer import VARIANTS, AgentSpec, DDQNTrainer, EpisodeLog, EvalLog, SafetyConfig
from safelane.rl.highway.config import HighwayConfig

from .checkpoint import CheckpointError, has_checkpoint, load_checkpoint, save_checkpoint
from .plots import constraint_curves, learning_curve, training_curves
from .shortcuts import traffic_range
from .tensorboard import BOARD_DIR, AgentBoards, require_tensorboard

CONFIG_FILE = "config.json"
CHECKPOINT_STEM = "checkpoint"
METRICS_FILE = "metrics.csv"
EVALS_FILE = "evals.csv"
CURVE_FILE = "learning_curve.png"
CONSTRAINT_FILE = "constraint.png"
"""Episodic return, cost against the limit and the multiplier over training (``lagrangian`` runs)."""
TRAINING_FILE = "training.png"
"""Return, collision rate, overrides, loss and epsilon over training (drawn when a run finishes)."""
FIGURES = (CURVE_FILE, CONSTRAINT_FILE, TRAINING_FILE)
"""The run's figures (each also as PDF)."""
RUN_FILES = (CONFIG_FILE, OPTIONS_FILE, METRICS_FILE, EVALS_FILE,
             *FIGURES, *(name.removesuffix(".png") + ".pdf" for name in FIGURES))
"""What a run writes before its first checkpoint (a directory holding only these starts over)."""
MAX_SEEDS = 4096
"""Most agents one run trains together."""
REPLAY_BYTES_PER_TRANSITION = 2 * 20 * 4 + 8 + 4 + 1
"""Bytes of one stored transition (obs, next_obs, action, reward, terminal)."""


@dataclass(frozen=True)
class TrainAgentConfig:
    """The run: what is trained and how (saved as config.json in the run directory)."""

    safety: Literal["none", "handcrafted", "both", "lagrangian"] = "handcrafted"
    """Safety variant: none, handcrafted, both (handcrafted + the learned module; needs predictor), or
    lagrangian (no shield: DDQN on ``r - lambda * cost`` with a PID multiplier on the episodic cost)."""
    episodes: int = 3500
    """Training episodes per agent (the paper's Table I)."""
    seed: int = 0
    """Seed of the first agent; agent i uses seed + i."""
    num_seeds: int = 1
    """Independent agents trained together in one batched computation."""
    eval_every: int = 100
    """Greedy evaluation every this many episodes (the paper's Fig. 4)."""
    eval_episodes: int = 20
    """Episodes per greedy evaluation (fixed seeds)."""
    eval_seed: int = 1_000_000
    """First seed of the evaluation episodes."""
    checkpoint_every_steps: int = 20_000
    """Lockstep steps between checkpoints (and one at the end)."""
    highway: HighwayConfig = field(default_factory=HighwayConfig)
    """The simulator."""
    ddqn: DDQNConfig = field(default_factory=DDQNConfig)
    """Learner hyperparameters."""
    penalties: SafetyConfig = field(default_factory=SafetyConfig)
    """Safety module penalties."""
    predictor: str | None = None
    """Frozen predictor artifact of the learned module (``both`` only)."""
    predictor_sha256: str | None = None
    """Its expected sha256 (none: any); the loaded file's is recorded, and a resume with another file
    is refused."""
    learned: LearnedSafetyConfig = field(default_factory=LearnedSafetyConfig)
    """What the learned module of ``both`` flags (the point prediction, or the risk head)."""
    lagrangian: LagrangianConfig = field(default_factory=LagrangianConfig)
    """The cost limit and PID gains of ``lagrangian`` (the cost itself is ``highway.cost``)."""

    def __post_init__(self) -> None:
        if self.safety not in VARIANTS:
            raise ConfigError(f"unknown safety variant {self.safety!r} (choose {', '.join(VARIANTS)})")
        if self.safety == "both" and self.predictor is None:
            raise ConfigError("safety 'both' needs predictor (a fit-rnn predictor.safetensors)")
        if self.safety != "both" and self.predictor is not None:
            raise ConfigError(f"predictor is only used with safety 'both' (not {self.safety!r})")
        if self.safety != "both" and self.learned != LearnedSafetyConfig():
            raise ConfigError(f"the learned options are only used with safety 'both' (not {self.safety!r})")
        if self.safety != "lagrangian" and self.lagrangian != LagrangianConfig():
            raise ConfigError("the cost limit and PID gains are only used with safety 'lagrangian' "
                              f"(not {self.safety!r})")
        for name in ("episodes", "num_seeds", "eval_every", "eval_episodes", "checkpoint_every_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_seeds > MAX_SEEDS:
            raise ConfigError(f"num_seeds must be <= {MAX_SEEDS}, got {self.num_seeds}")
        for name in ("seed", "eval_seed"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        """JSON form (nested configs as dicts)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "run config") -> TrainAgentConfig:
        """Inverse of :meth:`to_dict`, validated strictly; unknown keys are an error."""
        return parse_record(cls, data, where, ConfigError)

    @classmethod
    def read(cls, run_dir: Path) -> TrainAgentConfig:
        """The config.json of a run directory."""
        path = Path(run_dir) / CONFIG_FILE
        if not path.exists():
            raise ConfigError(f"{run_dir} is not a train-agent run ({CONFIG_FILE} missing)")
        return cls.from_dict(read_json_file(path, CheckpointError, "run config"), str(path))

    def replay_bytes(self) -> int:
        """Memory of the replay buffers of every agent."""
        capacity = self.ddqn.buffer_size + self.ddqn.collision_buffer_size
        return self.num_seeds * capacity * REPLAY_BYTES_PER_TRANSITION

    def specs(self) -> list[AgentSpec]:
        """The agents of this run."""
        return [AgentSpec(self.seed + i, self.safety) for i in range(self.num_seeds)]


@dataclass(frozen=True)
class RunState:
    """The train-agent state recorded in each checkpoint."""

    steps: int
    """Lockstep steps taken."""
    saves: int
    """Checkpoints written."""
    metrics_rows: int
    """Rows of metrics.csv that belong to this checkpoint."""
    eval_rows: int
    """Rows of evals.csv that belong to this checkpoint."""
    episodes: int | None = None
    """The episode target the run had when it was saved (None in checkpoints of older versions)."""

    def __post_init__(self) -> None:
        for name in ("steps", "saves", "metrics_rows", "eval_rows"):
            if getattr(self, name) < 0:
                raise CheckpointError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class TrainSummary:
    """What a finished (or interrupted) ``train-agent`` reports."""

    run_dir: str
    episodes_done: list[int]
    env_steps: list[int]
    wall_s: float
    env_steps_per_s: float
    final_eval: list[dict]
    constraint: dict | None = None
    """``lagrangian`` runs: OmniSafe's report - the episodic return and cost of the last 100 episodes
    (mean over agents), the cost limit, and the cost rate over all of training (cost per step)."""


def constraint_summary(episodes: list[dict], limit: float, last: int = 100) -> dict:
    """The constrained run's figures (see :attr:`TrainSummary.constraint`) from its metrics rows."""
    by_agent: dict[int, list[dict]] = {}
    for row in episodes:
        by_agent.setdefault(int(row["agent"]), []).append(row)
    tails = [sorted(rows, key=lambda r: int(r["episode"]))[-last:] for rows in by_agent.values()]
    return {"episodic_return": float(np.mean([np.mean([r["total_reward"] for r in t]) for t in tails])),
            "episodic_cost": float(np.mean([np.mean([r["cost"] for r in t]) for t in tails])),
            "cost_limit": limit, "last_episodes": min(len(t) for t in tails),
            "cost_rate": float(sum(r["cost"] for r in episodes) / max(1, sum(r["length"] for r in episodes)))}


def _episode_row(log: EpisodeLog) -> dict:
    row = log._asdict()
    for kind in ("overrides", "violations"):
        for name, value in row.pop(kind).items():
            row[f"{kind}_{name}"] = value
    return row


EPISODE_TYPES = {k: v for k, v in typing.get_type_hints(EpisodeLog).items()
                 if k not in ("overrides", "violations")}
"""Column types of metrics.csv (plus an int column per module count)."""
EVAL_TYPES = typing.get_type_hints(EvalLog)
"""Column types of evals.csv."""


def typed_row(row: dict[str, str], types: dict[str, type], where: str) -> dict:
    """A CSV row with each value as its column's type (``int``, ``float``, ``bool``, ``str``)."""
    out = {}
    for name, text in row.items():
        kind = types.get(name, int)
        try:
            if kind is bool:
                if text not in ("True", "False"):
                    raise ValueError(text)
                out[name] = text == "True"
            else:
                out[name] = kind(text)
        except (TypeError, ValueError):
            raise CheckpointError(f"{where}: column {name!r} holds {text!r}, not a {kind.__name__}") from None
    return out


def read_metrics(path: Path) -> list[dict]:
    """Every row of a run's metrics.csv, typed (for reports)."""
    with open(path, newline="") as fh:
        return [typed_row(row, EPISODE_TYPES, str(path)) for row in csv.DictReader(fh)]


def _csv_text(rows: list[dict]) -> str:
    if not rows:
        return ""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def _read_csv(path: Path, n_rows: int, fields: dict[str, type]) -> list[dict]:
    """The first ``n_rows`` rows of a run's CSV, checked to be whole rows of this run's columns."""
    if n_rows == 0:
        return []
    if not path.is_file():
        raise CheckpointError(f"{path} is missing but the checkpoint recorded {n_rows} rows")
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise CheckpointError(f"{path} is not a readable CSV ({type(exc).__name__})") from None
    if len(rows) < n_rows:
        raise CheckpointError(f"{path} has {len(rows)} rows but the checkpoint recorded {n_rows}")
    rows = rows[:n_rows]  # rows written after the checkpoint are replayed by the resumed run
    if set(rows[0]) != set(fields) or any(None in row or None in row.values() for row in rows):
        raise CheckpointError(f"{path} has other columns than this run writes, or rows with missing or "
                              "extra fields (edited or truncated)")
    return [typed_row(row, fields, str(path)) for row in rows]


class Run:
    """A run directory and the trainer it drives."""

    def __init__(self, cfg: TrainAgentConfig, run_dir: Path, resume: bool, swap_predictor: bool = False,
                 options: str | None = None, logger: str = "csv") -> None:
        run_dir = check_directory(run_dir, "run directory")
        if logger == "tensorboard":
            require_tensorboard()
        _check_memory(cfg)
        if resume and not started(run_dir):
            raise ConfigError(f"cannot resume {run_dir}: it does not exist (start the run without --resume)")
        if not (resume and has_checkpoint(run_dir, CHECKPOINT_STEM)):
            _check_new(run_dir)

        modules = learned_modules(cfg)
        if modules is not None:  # the digest as verified when it was loaded
            digest = modules["both"][0].predictor.sha256
            if cfg.predictor_sha256 not in (None, digest):
                raise ConfigError(f"predictor {cfg.predictor} has sha256 {digest}, not the predictor_sha256 "
                                  f"asked for ({cfg.predictor_sha256})")
            cfg = replace(cfg, predictor_sha256=digest)
        self.cfg, self.dir, self.swap_predictor, self.options = cfg, Path(run_dir), swap_predictor, options
        self.trainer = DDQNTrainer(cfg.specs(), cfg.highway, cfg.ddqn, cfg.penalties, cfg.episodes,
                                   cfg.eval_every, cfg.eval_episodes, cfg.eval_seed, extra_modules=modules,
                                   lagrangian=cfg.lagrangian)
        self.episodes: list[dict] = []
        self.evals: list[dict] = []
        self.steps = 0
        self.saves = 0
        if resume and has_checkpoint(self.dir, CHECKPOINT_STEM):
            self._resume()
        else:
            self._create(resume)
        self.boards = None if logger != "tensorboard" else AgentBoards(
            self.dir, [f"{s.variant}-seed{s.seed}" for s in cfg.specs()],
            [int(n) for n in self.trainer.counters["episodes_done"]])
        self.boarded = (len(self.episodes), len(self.evals))

    def _create(self, resume: bool) -> None:
        """Start the run from its beginning (a run that never checkpointed has nothing to keep)."""
        if resume and (self.dir / CONFIG_FILE).exists():
            self._check_compatible(TrainAgentConfig.read(self.dir))
        for name in RUN_FILES:
            (self.dir / name).unlink(missing_ok=True)
        shutil.rmtree(self.dir / BOARD_DIR, ignore_errors=True)
        for orphan in self.dir.glob(f"{CHECKPOINT_STEM}-*.safetensors"):  # arrays without a pointer
            orphan.unlink()
        self.dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.dir / CONFIG_FILE, json.dumps(self.cfg.to_dict(), indent=2))
        self._write_options()

    def _write_options(self) -> None:
        if self.options is not None:
            write_text_atomic(self.dir / OPTIONS_FILE, self.options)

    def _check_compatible(self, stored: TrainAgentConfig) -> None:
        differ = config_differences(stored, self.cfg)
        if self.swap_predictor:  # iterate: the same agent continues with a retrained predictor
            differ = [d for d in differ if d not in ("predictor", "predictor_sha256")]
        if differ:
            raise ConfigError(f"cannot resume {self.dir}: config differs in {', '.join(differ)}")
        if self.cfg.episodes < stored.episodes:
            raise ConfigError(f"cannot resume with fewer episodes ({self.cfg.episodes}) than the run "
                              f"was started with ({stored.episodes})")

    def _resume(self) -> None:
        stored = TrainAgentConfig.read(self.dir)
        self._check_compatible(stored)
        arrays, raw_state = load_checkpoint(self.dir, CHECKPOINT_STEM)
        state = parse_record(RunState, raw_state, str(self.dir / f"{CHECKPOINT_STEM}.json"), CheckpointError)
        self.trainer.load(arrays)
        self.steps, self.saves = state.steps, state.saves
        episode_fields = EPISODE_TYPES | dict.fromkeys(self.trainer.module_counts, int)
        self.episodes = _read_csv(self.dir / METRICS_FILE, state.metrics_rows, episode_fields)
        self.evals = _read_csv(self.dir / EVALS_FILE, state.eval_rows, EVAL_TYPES)

        saved_target = stored.episodes if state.episodes is None else state.episodes
        if self.cfg.episodes > saved_target:  # extending: agents that had finished evaluate again
            self.trainer.counters["next_eval"][...] = _next_evals(self.trainer, self.cfg.eval_every)
        if self.cfg != stored:
            write_text_atomic(self.dir / CONFIG_FILE, json.dumps(self.cfg.to_dict(), indent=2))
        self._write_options()

    def save(self) -> None:
        """Write metrics, the learning curve and a checkpoint (in that order: the checkpoint last)."""
        write_text_atomic(self.dir / METRICS_FILE, _csv_text(self.episodes))
        write_text_atomic(self.dir / EVALS_FILE, _csv_text(self.evals))
        if self.evals:
            learning_curve(self.evals, self.dir / CURVE_FILE,
                           title=f"{self.cfg.safety}: greedy evaluation every {self.cfg.eval_every} episodes")
        if self.cfg.safety == "lagrangian" and self.episodes:
            constraint_curves(self.episodes, self.cfg.lagrangian.cost_limit, self.dir / CONSTRAINT_FILE)
        if self.boards is not None:  # before the checkpoint: a resume purges what it does not keep
            self.boards.write(self.episodes[self.boarded[0]:], self.evals[self.boarded[1]:])
            self.boarded = (len(self.episodes), len(self.evals))
        self.saves += 1
        state = {"steps": self.steps, "saves": self.saves, "metrics_rows": len(self.episodes),
                 "eval_rows": len(self.evals), "episodes": self.cfg.episodes}
        save_checkpoint(self.dir, CHECKPOINT_STEM, self.trainer.arrays(), state, self.saves)

    def record(self, episodes: list[EpisodeLog], evals: list[EvalLog]) -> None:
        """Keep the logs of one step as typed rows (the CSV's text parses back to equal values)."""
        self.episodes += [_episode_row(e) for e in episodes]
        self.evals += [e._asdict() for e in evals]


def started(run_dir: Path) -> bool:
    """Whether a run was started in ``run_dir`` (checkpointed or not): resume it, else start it."""
    return Path(run_dir).is_dir()



def _check_new(run_dir: Path) -> None:
    """Refuse a directory that holds anything but the files of a run that never checkpointed."""
    if not run_dir.exists():
        return
    if has_checkpoint(run_dir, CHECKPOINT_STEM):
        raise ConfigError(f"run directory {run_dir} already exists and holds a run "
                          "(use --resume to continue it, or pick a new --run-dir)")
    foreign = [p.name for p in run_dir.iterdir() if not _run_file(p.name)]
    if foreign:
        raise ConfigError(f"run directory {run_dir} already exists and holds other files "
                          f"({', '.join(sorted(foreign)[:3])}); pick a new --run-dir")


def _run_file(name: str) -> bool:
    """Whether a file name is one a run writes (arrays of an unfinished checkpoint and temporaries too)."""
    return name in RUN_FILES or name == BOARD_DIR or name.startswith(".") or \
        re.fullmatch(rf"{CHECKPOINT_STEM}-[0-9]+\.safetensors", name) is not None


def _check_memory(cfg: TrainAgentConfig) -> None:
    """Refuse a run whose replay buffers (and their checkpoint copy) cannot fit in memory."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    need = 2 * cfg.replay_bytes()
    if need > total:
        raise ConfigError(f"{cfg.num_seeds} agent(s) with replay buffers of "
                          f"{cfg.ddqn.buffer_size + cfg.ddqn.collision_buffer_size:,} transitions need about "
                          f"{math.ceil(need / 2**30):,} GiB; this machine has {total / 2**30:.0f} GiB")


def learned_modules(cfg: TrainAgentConfig) -> dict[str, list] | None:
    """The learned safety module of ``both`` (its predictor must match the highway), else None."""
    if cfg.safety != "both":
        return None
    from safelane.training.learned_safety import load_learned_safety

    module = load_learned_safety(cfg.predictor, cfg.highway, cfg.penalties.dynamic_penalty, cfg.num_seeds,
                                 cfg.learned)
    return {"both": [module]}


def _next_evals(trainer: DDQNTrainer, every: int):
    done = trainer.counters["episodes_done"]
    return (done // every + 1) * every


def config_differences(a: TrainAgentConfig, b: TrainAgentConfig) -> list[str]:
    """Names of the fields (dotted for nested ones) that differ, ignoring ``episodes``."""
    da, db = _flatten(a.to_dict()), _flatten(b.to_dict())
    return sorted(k for k in da.keys() | db.keys() if k != "episodes" and da.get(k) != db.get(k))


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flatten(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def train_agent(cfg: TrainAgentConfig, run_dir: Path, resume: bool = False, progress: bool = True,
                max_steps: int | None = None, swap_predictor: bool = False,
                options: str | None = None, logger: str = "csv") -> TrainSummary:
    """Train (or resume) a run.

    Args:
        cfg: the run's configuration.
        run_dir: its directory.
        resume: continue the checkpoint in ``run_dir`` (or extend it to more episodes).
        progress: show a progress bar.
        max_steps: stop early after that many lockstep steps (tests).
        swap_predictor: on resume, accept a different predictor (``iterate``).
        options: the effective command options (YAML), written as ``config.yaml``.
        logger: ``csv`` (metrics.csv, evals.csv) or ``tensorboard`` (those and RUN_DIR/tensorboard/).
    """
    if resume and not started(Path(run_dir)):
        raise ConfigError(f"cannot resume {run_dir}: it does not exist (start the run without --resume)")
    with claim_run_dir(run_dir, "train-agent"):
        return _train(Run(cfg, run_dir, resume, swap_predictor, options, logger), cfg, progress, max_steps)


def _train(run: Run, cfg: TrainAgentConfig, progress: bool, max_steps: int | None) -> TrainSummary:
    """Drive a run's trainer until it is done (or ``max_steps``), recording and checkpointing."""
    trainer = run.trainer
    total = cfg.episodes * cfg.num_seeds
    start_steps, start = trainer.counters["env_steps"].sum(), time.perf_counter()
    steps_here = 0
    bar = progress_bar(total, f"train {cfg.safety}", "ep", disable=not progress,
                       initial=int(trainer.counters["episodes_done"].sum()), leave=False)
    collisions = sum(r["collision"] for r in run.episodes)
    try:
        while not trainer.done and (max_steps is None or steps_here < max_steps):
            episodes, evals = trainer.step()
            run.steps += 1
            steps_here += 1
            run.record(episodes, evals)
            crash_point("train:step")

            if episodes:
                collisions += sum(e.collision for e in episodes)
                rate = (trainer.counters["env_steps"].sum() - start_steps) / (time.perf_counter() - start)
                bar.update(len(episodes))
                bar.set_postfix(ret=f"{episodes[-1].total_reward:.1f}", coll=collisions,
                                steps_s=f"{rate:,.0f}", refresh=False)
            if run.steps % cfg.checkpoint_every_steps == 0:
                run.save()
        run.save()
        if trainer.done and run.episodes:
            training_curves(run.episodes, run.dir / TRAINING_FILE)
    finally:
        bar.close()
        if run.boards is not None:
            run.boards.close()
    wall = time.perf_counter() - start
    env_steps = trainer.counters["env_steps"]
    final = {}
    for row in run.evals:
        final[int(row["agent"])] = row
    constraint = constraint_summary(run.episodes, cfg.lagrangian.cost_limit) \
        if cfg.safety == "lagrangian" and run.episodes else None
    return TrainSummary(str(run.dir), trainer.counters["episodes_done"].tolist(), env_steps.tolist(),
                        wall, float(env_steps.sum() - start_steps) / max(wall, 1e-9),
                        [final[k] for k in sorted(final)], constraint)


def with_traffic(cfg: TrainAgentConfig, lo: int, hi: int) -> TrainAgentConfig:
    """The config with another traffic range."""
    highway = replace(cfg.highway, traffic=replace(cfg.highway.traffic, count_min=lo, count_max=hi))
    return replace(cfg, highway=highway)


@dataclass(frozen=True)
class TrainAgentOptions:
    """Options of ``safelane train-agent``."""

    run_dir: Path
    """Run directory (must be new unless resume)."""
    resume: bool = False
    """Continue an interrupted run, or extend a finished one to more episodes."""
    run: TrainAgentConfig = flatten(default_factory=TrainAgentConfig)
    """The run itself."""
    logger: Literal["csv", "tensorboard"] = "csv"
    """Training logs: csv (metrics.csv, evals.csv) or tensorboard (also RUN_DIR/tensorboard/, one run per
    agent; needs the tensorboard extra)."""


def run_command(options: TrainAgentOptions, session: Session) -> TrainSummary:
    """``safelane train-agent``: train, writing the effective options as ``config.yaml``."""
    return train_agent(options.run, options.run_dir, resume=options.resume, progress=session.progress,
                       options=dump_config(options), logger=options.logger)


def render(summary: TrainSummary, options: TrainAgentOptions) -> str:
    """The text summary of a training session."""
    lines = [f"trained {len(summary.episodes_done)} agent(s) to {summary.episodes_done} episodes, "
             f"{sum(summary.env_steps)} env-steps at {summary.env_steps_per_s:,.0f}/s this session"]
    for row in summary.final_eval:
        lines.append(f"  {row['variant']}/seed{row['seed']}: greedy return {float(row['mean_return']):.1f}, "
                     f"collision rate {float(row['collision_rate']):.2f} at episode {row['episode']}")
    if summary.constraint:
        c = summary.constraint
        lines.append(f"  last {c['last_episodes']} episodes: return {c['episodic_return']:.1f}, "
                     f"episodic cost {c['episodic_cost']:.2f} (limit {c['cost_limit']:g}); "
                     f"cost rate over training {c['cost_rate']:.4f} per step")
    lines.append(f"run directory: {summary.run_dir}")
    return "\n".join(lines)


COMMAND = Command(
    config=TrainAgentOptions, run=run_command, render=render, resume_from="run_dir",
    description="Train DDQN agents (the paper's Table I) on the batched highway. The run directory gets "
                "config.json, config.yaml (these options; replay them with --config), metrics.csv (per "
                "episode), evals.csv (greedy evaluation every eval-every episodes on fixed seeds), "
                "learning_curve.png, training.png (return, collision rate, overrides, loss and epsilon; "
                "figures also as PDF), tensorboard/ with --logger tensorboard, and a resumable "
                "checkpoint. Several num-seeds train together in one batched computation. --resume "
                "reads the run's config.yaml: give only what changes (e.g. --episodes to extend).",
    aliases={"--checkpoint-every": "checkpoint_every_steps",
             "--dynamic-penalty": "penalties.dynamic_penalty", "--learned-signal": "learned.signal",
             "--risk-threshold": "learned.risk_threshold", "--risk-penalty": "learned.risk_penalty",
             "--cost-limit": "lagrangian.cost_limit"},
    shortcuts={"--traffic": traffic_range("highway.traffic")},
)
"""``safelane train-agent``."""
