"""``predictor-report``: score a frozen predictor on any dataset version."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safelane.core.options import Command, Session


@dataclass(frozen=True)
class PredictorReportOptions:
    """Options of ``safelane predictor-report``."""

    predictor: str
    """A predictor .safetensors artifact."""
    dataset: str
    """Dataset version to score it on, NAME@vN (NAME = its latest)."""
    out: str | None = None
    """Report directory (default: beside the artifact, report-NAME-vN)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""
    memory_mb: float | None = None
    """A memory cap, MB: a version whose windows would exceed it in memory is streamed from its row
    groups, and a seeded sample of whole episodes within the cap is scored (the report says how many)."""
    include_seen: bool = False
    """Also score the episodes the artifact was trained or validated on, found in any version derived
    from its training data (by default they are left out, and the report says how many)."""


@dataclass(frozen=True)
class ReportResult:
    """A written report."""

    report: dict[str, Any]
    """The content of report.json."""
    out: str
    """Its directory."""


def run_command(options: PredictorReportOptions, session: Session) -> ReportResult:
    """Score the artifact and write report.json, report.md and the PNGs."""
    from safelane.datasets.opening import store_root
    from safelane.datasets.store import DatasetStore
    from safelane.predictor.scoring import predictor_report

    report, out = predictor_report(options.predictor, DatasetStore(store_root(options.store)),
                                   options.dataset, options.out, memory_mb=options.memory_mb,
                                   include_seen=options.include_seen)
    return ReportResult(report, str(out))


def render(result: ReportResult, options: PredictorReportOptions) -> str:
    """report.md, the artifact's lineage and where the files are."""
    out = Path(result.out)
    chain = " <- ".join(f"{c['artifact']} ({c['dataset']})" for c in result.report["lineage"])
    figures = "error_vs_horizon.png, pr_curve.png, feature_errors.png" + \
        (", reliability.png" if "oracle" in result.report else "")
    return (out / "report.md").read_text() + \
        f"lineage: {chain}\nreport: {out}/report.md, report.json, {figures}"


COMMAND = Command(
    threads=True,
    config=PredictorReportOptions, run=run_command, render=render,
    to_json=lambda result: json.loads((Path(result.out) / "report.json").read_text()),
    description="Evaluate an existing predictor artifact (and the persistence and constant-velocity "
                "baselines) on a dataset version, e.g. rollouts of a different policy, and write "
                "report.json, report.md and the PNGs. On the version it was trained on only its test "
                "split is used; on any other, episodes it trained or validated on (a filter, split or "
                "merge of its data) are left out unless --include-seen.",
)
"""``safelane predictor-report``."""


