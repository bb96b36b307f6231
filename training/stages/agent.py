"""Train DDQN agents (one or several seeds) in a resumable run directory.

The directory's format is :mod:`safelane.training.runtime.agent_runs`.

``--resume`` continues an interrupted run exactly, or extends a finished one to more episodes.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from safelane.core.errors import ConfigError, Interrupted
from safelane.core.failpoints import crash_point
from safelane.core.fileio import check_directory, write_text_atomic
from safelane.core.options import OPTIONS_FILE
from safelane.core.progress import progress_bar
from safelane.core.records import parse_record
from safelane.core.rundirs import claim_run_dir
from safelane.rl.agent.config import ORACLE_SIGNAL_THRESHOLD, EpisodeLog, EvalLog, oracle_samples
from safelane.rl.agent.trainer import DDQNTrainer
from safelane.training.reports.plots import constraint_curves, learning_curve, training_curves
from safelane.training.runtime.agent_runs import (
    CHECKPOINT_STEM,
    CONSTRAINT_FILE,
    CURVE_FILE,
    EPISODE_TYPES,
    EVAL_TYPES,
    EVALS_FILE,
    METRICS_FILE,
    RUN_FILES,
    TRAINING_FILE,
    RunState,
    _check_new,
    _csv_text,
    _episode_row,
    _read_csv,
    config_differences,
    started,
)
from safelane.training.runtime.checkpoint import (
    CheckpointError,
    has_checkpoint,
    load_checkpoint,
    read_pointer,
    save_checkpoint,
)
from safelane.training.runtime.configs import CONFIG_FILE, TrainAgentConfig
from safelane.training.runtime.tensorboard import BOARD_DIR, AgentBoards, require_tensorboard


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

        modules, cfg = extra_modules(cfg)
        self.cfg, self.dir, self.swap_predictor, self.options = cfg, Path(run_dir), swap_predictor, options
        self.trainer = DDQNTrainer(cfg.specs(), cfg.highway, cfg.ddqn, cfg.penalties, cfg.episodes,
                                   cfg.eval_every, cfg.eval_episodes, cfg.eval_seed, extra_modules=modules,
                                   lagrangian=cfg.lagrangian)
        self.episodes: list[dict] = []
        self.evals: list[dict] = []
        self.steps = 0
        self.saves = 0
        self.kept: tuple[int, list[int]] | None = None
        """The last checkpoint's lockstep step and episodes done per agent (None: none yet)."""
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
        self.kept = (self.steps, self.trainer.counters["episodes_done"].tolist())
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
        save_checkpoint(self.dir, CHECKPOINT_STEM, self.trainer.arrays(copy=False), state, self.saves)
        self.kept = (self.steps, self.trainer.counters["episodes_done"].tolist())

    def record(self, episodes: list[EpisodeLog], evals: list[EvalLog]) -> None:
        """Keep the logs of one step as typed rows (the CSV's text parses back to equal values)."""
        self.episodes += [_episode_row(e) for e in episodes]
        self.evals += [e._asdict() for e in evals]


def _check_memory(cfg: TrainAgentConfig) -> None:
    """Refuse a run whose replay buffers (and, on a resume, the checkpoint read beside them) cannot fit."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    need = 2 * cfg.replay_bytes()
    if need > total:
        raise ConfigError(f"{cfg.num_seeds} agent(s) with replay buffers of "
                          f"{cfg.ddqn.buffer_size + cfg.ddqn.collision_buffer_size:,} transitions need about "
                          f"{math.ceil(need / 2**30):,} GiB; this machine has {total / 2**30:.0f} GiB")


def extra_modules(cfg: TrainAgentConfig) -> tuple[dict[str, list] | None, TrainAgentConfig]:
    """The modules beside the handcrafted one, and ``cfg`` with the digests of what they loaded.

    The learned module of ``both`` (its predictor must match the highway) and the user's own
    ``safety_module``; a digest that differs from one the config asks for is refused.
    """
    modules: dict[str, list] = {}
    if cfg.safety == "both" and oracle_samples(cfg.learned.signal) is not None:
        modules["both"] = [oracle_signal(cfg)]
    elif cfg.safety == "both":
        from safelane.shield.learned import load_learned_safety

        learned = load_learned_safety(cfg.predictor, cfg.highway, cfg.penalties.dynamic_penalty,
                                      cfg.num_seeds, cfg.learned)
        cfg = _recorded(cfg, "predictor", learned.predictor.sha256)
        modules["both"] = [learned]
    if cfg.shield is not None:
        from safelane.shield.build import training_shield

        shield = training_shield(cfg.shield, cfg.highway, cfg.num_seeds, cfg.penalties.handcraft_penalty)
        cfg = _recorded(cfg, "shield", getattr(shield.source, "sha256", None))
        modules.setdefault(cfg.safety, []).append(shield)
    if cfg.safety_module is not None:
        from safelane.shield.user_module import user_safety_module

        user = user_safety_module(cfg.safety_module, cfg.highway)
        cfg = _recorded(cfg, "safety_module", user.sha256)
        modules.setdefault(cfg.safety, []).append(user)
    return modules or None, cfg


def oracle_signal(cfg: TrainAgentConfig):
    """The learned module of ``--learned-signal oracle:N`` (the simulator oracle as a perfect predictor)."""
    from safelane.rl.agent.safety import HandcraftedSafety
    from safelane.shield.oracle_signal import OracleSignal

    learned = cfg.learned
    threshold = ORACLE_SIGNAL_THRESHOLD if learned.risk_threshold is None else learned.risk_threshold
    return OracleSignal(oracle_samples(learned.signal), learned.horizon, threshold,
                        cfg.penalties.dynamic_penalty, cfg.num_seeds, HandcraftedSafety(cfg.highway, 0.0),
                        seed=cfg.seed)


def _recorded(cfg: TrainAgentConfig, what: str, digest: str | None) -> TrainAgentConfig:
    """``cfg`` with ``<what>_sha256`` set to the loaded ``digest`` (refused if it asked for another)."""
    asked = getattr(cfg, f"{what}_sha256")
    if asked not in (None, digest):
        raise ConfigError(f"{what.replace('_', ' ')} {getattr(cfg, what)} has sha256 {digest}, not the "
                          f"{what}_sha256 asked for ({asked})")
    return replace(cfg, **{f"{what}_sha256": digest})


def _next_evals(trainer: DDQNTrainer, every: int):
    done = trainer.counters["episodes_done"]
    return (done // every + 1) * every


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
        run = None
        try:
            run = Run(cfg, run_dir, resume, swap_predictor, options, logger)
            return _train(run, cfg, progress, max_steps)
        except KeyboardInterrupt:
            kept = run.kept if run is not None else _checkpoint_steps(Path(run_dir))
            _drop_unkept(Path(run_dir))
            raise Interrupted(interrupt_note(run.steps if run is not None else None, kept,
                                             cfg.checkpoint_every_steps, Path(run_dir)),
                              kept=kept is not None) from None
        except BaseException:
            _drop_unkept(Path(run_dir))
            raise


def _drop_unkept(run_dir: Path) -> None:
    """After a failure, remove what a run that never checkpointed wrote: it has nothing to keep.

    A bad predictor, a failing plug-in or an interrupt before the first checkpoint leaves no
    ``config.json`` behind that another command (``fit-rnn``) would take for a fresh directory.
    """
    if has_checkpoint(run_dir, CHECKPOINT_STEM):
        return
    for name in RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    shutil.rmtree(run_dir / BOARD_DIR, ignore_errors=True)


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
        limit_s = cfg.time_limit_s
        while not trainer.done and (max_steps is None or steps_here < max_steps) and \
                (limit_s is None or time.perf_counter() - start < limit_s):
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
            training_curves(run.episodes, run.dir / TRAINING_FILE, loss=cfg.ddqn.loss)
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


def interrupt_note(steps: int | None, kept: tuple[int, list[int] | None] | None, every: int,
                   run_dir: Path) -> str:
    """What an interrupted run kept: its last checkpoint, or nothing.

    Args:
        steps: the lockstep steps the run had taken (None: stopped while starting).
        kept: the last checkpoint's lockstep step and episodes done per agent (None: no checkpoint).
        every: the steps between checkpoints.
        run_dir: the run directory.
    """
    if kept is None:
        when = f"stopped at lockstep step {steps:,}" if steps is not None else "stopped while starting"
        return (f"nothing was saved: {when}, before the first checkpoint (step {every:,}, "
                "--checkpoint-every-steps); running again starts the run over")
    step, episodes = kept
    lost = f"; the {steps - step:,} steps after it are lost" if steps is not None and steps > step else ""
    done = f" (episodes done per agent: {', '.join(map(str, episodes))})" if episodes else ""
    return f"kept the checkpoint of lockstep step {step:,}{done} in {run_dir}{lost}"


def _checkpoint_steps(run_dir: Path) -> tuple[int, None] | None:
    """The lockstep step of the checkpoint in ``run_dir``, as its pointer says (None: none or unreadable)."""
    try:
        pointer = read_pointer(run_dir, CHECKPOINT_STEM)
        return parse_record(RunState, pointer.state, str(run_dir / f"{CHECKPOINT_STEM}.json"),
                            CheckpointError).steps, None
    except (CheckpointError, OSError):
        return None


def train_stage(cfg, run_dir: Path, progress: bool, swap_predictor: bool = False, logger: str = "csv"):
    """Train ``run_dir`` to ``cfg.episodes``: start it, or resume it if it was started before.

    A run interrupted before its first checkpoint holds nothing worth keeping and starts over (see
    :class:`Run`); one with a checkpoint continues exactly.
    """
    from safelane.training.runtime.agent_runs import started
    from safelane.training.stages.agent import train_agent

    return train_agent(cfg, run_dir, resume=started(run_dir), progress=progress,
                       swap_predictor=swap_predictor, logger=logger)
