"""The agent run directory: its files, its config (``config.json``), its checkpoint state and its rows.

A run directory holds ``config.json`` (the resolved run config, checked on resume), ``config.yaml``
(the effective options of the command, which ``--config`` replays), ``metrics.csv`` (one row per training
episode per agent), ``evals.csv`` (greedy evaluation every ``eval_every`` episodes on fixed seeds),
``learning_curve.png``, ``training.png`` (return, collisions, overrides, loss and epsilon over
training; figures also as PDF), ``tensorboard/`` with ``--logger tensorboard``, and a crash-safe
checkpoint (``checkpoint.json`` + ``checkpoint-N.safetensors``: networks, Adam moments, replay
buffers, simulator state, random streams and counters). Trained agents load back as policies
(:func:`load_agents`).
"""

from __future__ import annotations

import csv
import io
import re
import typing
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from safelane.core.checks import check_fields
from safelane.core.errors import ConfigError
from safelane.core.options import OPTIONS_FILE
from safelane.rl.agent.config import (
    SHIELDED_VARIANTS,
    EpisodeLog,
    EvalLog,
)
from safelane.rl.highway.config import HighwayConfig
from safelane.training.runtime.checkpoint import (
    CheckpointError,
    has_checkpoint,
    load_checkpoint,
)
from safelane.training.runtime.configs import CONFIG_FILE, TrainAgentConfig
from safelane.training.runtime.tensorboard import BOARD_DIR

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.rl.highway.policies import Policy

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
        check_fields(self, ("steps", "saves", "metrics_rows", "eval_rows"), at_least=0, error=CheckpointError)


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


def config_differences(a: TrainAgentConfig, b: TrainAgentConfig) -> list[str]:
    """Names of the fields (dotted for nested ones) that differ, but ``episodes`` and ``time_limit_s``."""
    da, db = _flatten(a.to_dict()), _flatten(b.to_dict())
    free = ("episodes", "time_limit_s")
    return sorted(k for k in da.keys() | db.keys() if k not in free and da.get(k) != db.get(k))


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flatten(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


@dataclass(frozen=True)
class NamedPolicy:
    """A policy to evaluate, with its shield and the highway it was trained on."""

    name: str
    """The report's name (``VARIANT/seedN``, ``rule``, ``module:attribute``; `` [SHIELD]`` appended
    when evaluated behind a named shield)."""
    policy: Policy
    """The policy."""
    shielded: bool
    """The handcrafted runtime shield is active (the variant's own shield)."""
    highway: HighwayConfig
    """The highway it was trained on."""
    shield: str | None = None
    """A named runtime shield instead of the variant's own (``none``, ``handcrafted``,
    ``[handcrafted+]SOURCE@TAU``; :mod:`safelane.shield.build`)."""
    horizon: int = 5
    """k of that shield's risk source."""


def load_agents(run_dir: Path) -> list[NamedPolicy]:
    """The greedy policies of every agent of a train-agent run (final checkpoint)."""
    import numpy as np

    from safelane.core.rundirs import owner_of
    from safelane.rl.agent.policy import GreedyQPolicy
    from safelane.rl.agent.qnet import N_PARAMS

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"agent run {run_dir} is not a directory")
    owner = owner_of(run_dir)
    if owner not in (None, "train-agent"):
        raise ConfigError(f"{run_dir} holds a run of {owner}, not an agent (give a train-agent run "
                          "directory)")
    cfg = TrainAgentConfig.read(run_dir)
    arrays, _ = load_checkpoint(run_dir, CHECKPOINT_STEM)

    theta = arrays.get("agents.theta")
    if theta is None or theta.shape != (cfg.num_seeds, N_PARAMS) or theta.dtype != np.float32:
        shape = None if theta is None else list(theta.shape)
        raise CheckpointError(f"checkpoint of {run_dir} has wrong shapes: agents.theta is {shape}, "
                              f"expected {[cfg.num_seeds, N_PARAMS]}")
    return [NamedPolicy(f"{spec.variant}/seed{spec.seed}", GreedyQPolicy(theta[i]),
                        spec.variant in SHIELDED_VARIANTS, cfg.highway) for i, spec in enumerate(cfg.specs())]


def load_agent_runs(runs: list[str] | list[Path]) -> list[tuple[NamedPolicy, str]]:
    """The agents of several train-agent runs with their run, each named once.

    Agents of one run are ``VARIANT/seedN``; compared across runs they are ``RUN/VARIANT/seedN`` (the run
    directory as given), so two runs of one variant are four agents, never two averaged "seeds".

    Raises:
        ConfigError: a run given twice, or one that is not a train-agent run.
    """
    seen: dict[Path, str] = {}
    for run in runs:
        resolved = Path(run).resolve()
        if resolved in seen:
            raise ConfigError(f"agent run {run} is given twice (also as {seen[resolved]})")
        seen[resolved] = str(run)
    loaded = [(str(run).rstrip("/") or "/", load_agents(Path(run))) for run in runs]
    if len(loaded) == 1:
        return [(p, run) for run, agents in loaded for p in agents]
    return [(replace(p, name=f"{run}/{p.name}"), run) for run, agents in loaded for p in agents]


class Agent:
    """A trained agent of a run directory, acting as Stable-Baselines3's models do (``predict``).

    Its action is the greedy one of its Q-network for the normalized observation the env returns; the
    shield it was trained behind (``shielded``) is not applied here, since it needs the physical state.
    """

    def __init__(self, named: NamedPolicy) -> None:
        self.name, self.shielded, self.highway = named.name, named.shielded, named.highway
        self._policy = named.policy

    def __repr__(self) -> str:
        return f"Agent({self.name!r}, shielded={self.shielded})"

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """``(action, None)`` for one observation ``(20,)``, or ``(actions (n,), None)`` for ``(n, 20)``.

        ``state``, ``episode_start`` and ``deterministic`` are accepted for SB3's signature; the policy
        is greedy and keeps no state.
        """
        import numpy as np

        from safelane.core.definitions import STATE_DIM

        obs = np.asarray(observation, dtype=np.float32)
        if obs.shape[-1:] != (STATE_DIM,) or obs.ndim not in (1, 2):
            raise ConfigError(f"observation must be ({STATE_DIM},) or (n, {STATE_DIM}), "
                              f"got shape {obs.shape}")
        actions = self._policy.act(np.atleast_2d(obs), None)
        return (int(actions[0]) if obs.ndim == 1 else actions), None


def load_agent(run_dir: str | Path, name: str | None = None) -> Agent:
    """An agent of a train-agent run (its first, or the one named ``VARIANT/seedN``), final checkpoint."""
    agents = load_agents(Path(run_dir))
    if name is None:
        return Agent(agents[0])
    by_name = {a.name: a for a in agents}
    if name not in by_name:
        raise ConfigError(f"{run_dir} has no agent {name!r}; it has {', '.join(by_name)}")
    return Agent(by_name[name])


class _Uniform:
    """The ``random`` policy's greedy part: never used, since it explores every step (epsilon 1)."""

    def act(self, obs, states):
        import numpy as np

        return np.zeros(len(obs), dtype=np.int64)


def random_policy(highway: HighwayConfig | None = None) -> NamedPolicy:
    """``collect --policy random``: uniform actions, drawn by the collection's exploration (epsilon 1).

    Its actions come from each shard's seeded exploration stream, so they do not depend on the backend.
    """
    return NamedPolicy("random", _Uniform(), False, highway if highway is not None else HighwayConfig())


def rule_policy(highway: HighwayConfig | None = None) -> NamedPolicy:
    """The scripted ``rule`` baseline as a policy to evaluate."""
    from safelane.rl.highway.policies import RulePolicy

    highway = highway if highway is not None else HighwayConfig()
    return NamedPolicy("rule", RulePolicy(highway), False, highway)
