"""The typed records that pass between the stages and the reports.

Stage outputs (:class:`TrainOutput`, :class:`CollectOutput`, :class:`EvaluationOutput`,
:class:`ReportOutput`; a fit's is its :class:`FitSummary`) are frozen
dataclasses: the stage runner records them as JSON beside their wall time and hands them back typed.

An evaluation row is built once, from the episodes' statistics, and read by the evaluation report, the
Pareto front, the reproduce report and the iterate loop as attributes, never as loose keys. On disk it
is its :meth:`EvaluationRow.to_dict` (``rows.json``, ``evaluation.csv``, ``--json``), read back with
:meth:`EvaluationRow.from_dict`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from safelane.core.errors import SafelaneError
from safelane.core.records import parse_record, read_json_file
from safelane.rl.agent.episode_stats import EpisodeStats


@dataclass(frozen=True, kw_only=True)
class EvaluationRow(EpisodeStats):
    """One policy at one traffic density: the statistics of its evaluation episodes."""

    LEADING: ClassVar[tuple[str, ...]] = ("policy", "traffic", "shield")

    policy: str
    """The policy's name (``VARIANT/seedN`` for an agent, ``rule`` for the baseline)."""
    traffic: int
    """Traffic vehicles of every episode."""
    shield: bool
    """Whether the handcrafted shield was active (a runtime shield)."""

    @classmethod
    def from_stats(cls, policy: str, traffic: int, shield: bool, stats: EpisodeStats) -> EvaluationRow:
        """The row of one policy's statistics at one density."""
        return cls(policy=policy, traffic=traffic, shield=shield, **stats.statistics())

    @classmethod
    def from_dict(cls, data: Any, where: str = "evaluation row") -> EvaluationRow:
        """Inverse of :meth:`to_dict`, validated strictly."""
        return parse_record(cls, data, where, SafelaneError)


def rows_json(rows: list[EvaluationRow]) -> str:
    """The rows as ``rows.json`` holds them (one row a JSON object, in field order)."""
    return json.dumps([r.to_dict() for r in rows], indent=1)


def read_evaluation_csv(path: Path) -> list[EvaluationRow]:
    """The evaluation rows of an ``evaluation.csv``, as the evaluation report wrote them.

    Each interval ``x_ci95`` is its ``x_ci95_lo`` and ``x_ci95_hi`` columns, the cause counts
    ``cause=n;...``, every number at full precision (Python's shortest repr reads back exactly), so the
    rows are those the report was made from.
    """
    import csv
    import io
    import typing

    types = typing.get_type_hints(EvaluationRow)
    text = path.read_text()
    rows = []
    for i, record in enumerate(csv.DictReader(io.StringIO(text))):
        missing = [c for c in _csv_columns() if record.get(c) is None]
        if missing:
            raise SafelaneError(f"{path}: row {i} has no value for column {missing[0]!r}")
        try:
            data = _csv_cells(record, types)
        except ValueError as exc:
            raise SafelaneError(f"{path}: row {i}: {exc}") from None
        rows.append(EvaluationRow.from_dict(data, f"{path}: row {i}"))
    return rows


def _csv_columns() -> list[str]:
    """The columns of ``evaluation.csv``: each field, an interval as its ``_lo`` and ``_hi``."""
    names = [f.name for f in dataclasses.fields(EvaluationRow)]
    return [c for n in names for c in ((f"{n}_lo", f"{n}_hi") if n.endswith("_ci95") else (n,))]


def _csv_cells(record: dict[str, str], types: dict[str, Any]) -> dict[str, Any]:
    """One ``evaluation.csv`` record as the JSON form of its row (the inverse of the report's cells)."""
    data: dict[str, Any] = {}
    for f in dataclasses.fields(EvaluationRow):
        kind = types[f.name]
        if f.name.endswith("_ci95"):
            data[f.name] = [float(record[f"{f.name}_lo"]), float(record[f"{f.name}_hi"])]
        elif f.name == "collision_causes":
            data[f.name] = {k: int(v) for k, v in (c.split("=") for c in record[f.name].split(";") if c)}
        else:
            data[f.name] = _scalar_cell(f.name, kind, record[f.name])
    return data


def _scalar_cell(name: str, kind: type, text: str) -> Any:
    """A CSV cell as the field's type (``True``/``False`` for a bool); ValueError naming the field."""
    if kind is bool:
        if text not in ("True", "False"):
            raise ValueError(f"{name} is {text!r}, not True or False")
        return text == "True"
    return kind(text)


def read_rows(path: Path) -> list[EvaluationRow]:
    """The evaluation rows a ``rows.json`` holds, each validated (one clear error for a bad file)."""
    data = read_json_file(path, SafelaneError, "evaluation rows")
    if not isinstance(data, list):
        raise SafelaneError(f"{path}: must hold a list of evaluation rows, got {type(data).__name__}")
    return [EvaluationRow.from_dict(row, f"{path}: row {i}") for i, row in enumerate(data)]


@dataclass(frozen=True)
class TrainOutput:
    """A training stage: one variant's run directory and its throughput."""

    run_dir: str
    """The variant's run directory (its seeds in lockstep, or one sub-directory per seed)."""
    env_steps: int
    """Environment steps of every seed together."""
    env_steps_per_s: float
    """Their rate in the last session (summed over seeds trained apart)."""


@dataclass(frozen=True)
class CollectOutput:
    """A collect stage: the version it published."""

    dataset: str
    """Its id (``NAME@vN``)."""


@dataclass(frozen=True)
class EvaluationOutput:
    """An evaluation stage: where its report is and how many policies it judged."""

    dir: str
    """The report directory (``evaluation.*``, ``rows.json``, ``pareto.*``)."""
    policies: int
    """Policies evaluated."""


@dataclass(frozen=True)
class ReportOutput:
    """The reproduce report stage: its files."""

    report: str
    """``report.md``."""
    claims: str
    """``claims.json``."""
    figures: list[str]
    """The figures beside them."""


@dataclass(frozen=True)
class FitSummary:
    """What a fit produced (the fit stage's outputs, and ``fit-rnn --json``)."""

    artifact: str
    sha256: str
    dataset: str
    cell: str
    epochs: int
    windows: dict[str, int]
    fit_seconds: float
    summary: dict[str, Any]
    risk_threshold: dict[str, Any] | None = None
    """The risk head's flag threshold and what it gave on the validation split (risk heads only)."""
    notes: tuple[str, ...] = ()
    """What the report left out and why (an oracle row for another horizon)."""


@dataclass(frozen=True)
class IterationTrainOutput:
    """An ``iterate`` training stage: the agent's run directory and the predictor it trained beside."""

    run_dir: str
    """The agent's run directory (one agent carried through every iteration)."""
    predictor: str
    """The artifact of its learned module in this iteration."""


@dataclass(frozen=True)
class DensityCollisions:
    """One density of an agent's evaluation."""

    traffic: int
    """Traffic vehicles."""
    episodes: int
    """Episodes evaluated."""
    collisions: int
    """Episodes that ended in a collision."""


@dataclass(frozen=True)
class AgentEvaluation:
    """An ``iterate`` evaluation stage: the agent over the density grid, pooled and per density."""

    episodes: int
    """Episodes over every density."""
    collisions: int
    """Of them, those that ended in a collision."""
    collision_rate: float
    """collisions / episodes."""
    mean_return: float
    """Episode-weighted mean return."""
    per_density: list[DensityCollisions]
    """Each density's counts."""

    @classmethod
    def of(cls, rows: list[EvaluationRow]) -> AgentEvaluation:
        """The pooled figures of one agent's evaluation rows."""
        n = sum(r.episodes for r in rows)
        return cls(n, sum(r.collisions for r in rows), sum(r.collisions for r in rows) / n,
                   sum(r.mean_return * r.episodes for r in rows) / n,
                   [DensityCollisions(r.traffic, r.episodes, r.collisions) for r in rows])


@dataclass(frozen=True)
class EpisodeRow:
    """One evaluation episode of one policy behind one shield (a row of ``episodes.csv``).

    Episodes of two shields are the same episode where ``traffic``, ``env_seed`` and ``index`` agree:
    the first episode of an environment starts from the same reset under every shield; a later one
    continues the environment's random stream, so its start differs between shields, and the pair is
    two independent draws of that slot (still a valid pair, without the variance a common start cancels).
    """

    policy: str
    """The policy's name (``VARIANT/seedN``, ``rule`` or ``module:attribute``), without the shield."""
    shield: str
    """The shield it drove behind (its spec; empty for the policy's own)."""
    traffic: int
    """Traffic vehicles of the episode."""
    env_seed: int
    """The seed of the environment that ran it."""
    index: int
    """Its place among that environment's episodes (0 first)."""
    steps: int
    """Steps taken."""
    collision: bool
    """It ended in a collision."""
    responsible: bool
    """The ego was responsible for that collision by RSS (False without one)."""
    collision_cause: str
    """The collision's class (``none`` without one)."""
    mean_speed_mps: float
    """Mean ego speed over its steps [m/s]."""
    total_return: float
    """Undiscounted return."""
    overrides: int
    """Actions the runtime shield replaced."""
    cost: float
    """Episodic cost."""

    @property
    def key(self) -> tuple[int, int, int]:
        """What pairs it with the same episode behind another shield: (traffic, env_seed, index)."""
        return (self.traffic, self.env_seed, self.index)


EPISODES_FILE = "episodes.csv"
"""Every evaluation episode's row, beside ``evaluation.csv``."""


def write_episodes_csv(rows: list[EpisodeRow], path: Path) -> None:
    """``rows`` as CSV (full precision), written atomically."""
    import csv
    import io

    from safelane.core.fileio import write_text_atomic

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=[f.name for f in dataclasses.fields(EpisodeRow)])
    writer.writeheader()
    writer.writerows(dataclasses.asdict(r) for r in rows)
    write_text_atomic(path, buf.getvalue())


def read_episodes_csv(path: Path) -> list[EpisodeRow]:
    """The rows of an ``episodes.csv``; a row that is not one (a missing or malformed cell) in one line."""
    import csv
    import io
    import typing

    types = typing.get_type_hints(EpisodeRow)
    out = []
    for i, record in enumerate(csv.DictReader(io.StringIO(path.read_text()))):
        data: dict[str, Any] = {}
        for f in dataclasses.fields(EpisodeRow):
            cell = record.get(f.name)
            if cell is None:
                raise SafelaneError(f"{path}: row {i} has no value for column {f.name!r}")
            try:
                data[f.name] = _scalar_cell(f.name, types[f.name], cell)
            except ValueError as exc:
                raise SafelaneError(f"{path}: row {i}: {exc}") from None
        out.append(EpisodeRow(**data))
    return out
