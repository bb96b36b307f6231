"""``train-agent``: train DDQN agents (one or several seeds) and keep a resumable run directory.

The training is :mod:`safelane.training.stages.agent`, the run directory's format
:mod:`safelane.training.runtime.agent_runs`; this module is the command line. ``--resume`` continues an
interrupted run exactly, or extends a finished one to more episodes.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from safelane.core.errors import Interrupted
from safelane.core.options import Command, Session, dump_config, flatten
from safelane.training.runtime.configs import TrainAgentConfig
from safelane.training.runtime.shortcuts import traffic_range

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.training.stages.agent import TrainSummary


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
    from safelane.training.stages.agent import train_agent

    try:
        return train_agent(options.run, options.run_dir, resume=options.resume, progress=session.progress,
                           options=dump_config(options), logger=options.logger)
    except Interrupted as exc:
        if not exc.kept:
            raise
        raise Interrupted(f"{exc}; resume with: safelane train-agent --run-dir "
                          f"{shlex.quote(str(options.run_dir))} --resume", kept=True) from None


def train_agent(config: TrainAgentConfig, run_dir: str | Path, *, resume: bool = False, progress: bool = True,
                logger: Literal["csv", "tensorboard"] = "csv", threads: int | None = None) -> TrainSummary:
    """Train from Python exactly as ``safelane train-agent`` does (``safelane.train_agent``).

    The run directory gets the same files: ``config.json``, ``config.yaml`` (so ``safelane train-agent
    --resume --run-dir RUN_DIR`` continues it from the command line), metrics, evaluations, figures and
    a resumable checkpoint. Your own predictor and safety module are named in ``config`` as
    ``module:attribute`` (``predictor``, ``safety_module``), so a resume finds them again.

    Args:
        config: the run (``safelane.TrainAgentConfig``).
        run_dir: its directory (new, unless ``resume``).
        resume: continue an interrupted run, or extend a finished one to ``config.episodes``.
        progress: show a progress bar.
        logger: ``csv``, or ``tensorboard`` too.
        threads: threads for the agents' kernels (``--threads``; none: every core). The agents trained
            are the same for every count.

    Returns:
        What the session trained, with each agent's last greedy evaluation.
    """
    options = TrainAgentOptions(Path(run_dir), resume, config, logger)
    if threads is not None:
        from safelane.core.threads import apply_threads

        apply_threads(threads)
    return run_command(options, Session(progress=progress))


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
    threads=True, kernels=True,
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
             "--oracle-horizon": "learned.horizon",
             "--cost-limit": "lagrangian.cost_limit"},
    shortcuts={"--traffic": traffic_range("highway.traffic")},
)
"""``safelane train-agent``."""
