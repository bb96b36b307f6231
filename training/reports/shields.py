"""What a risk source buys behind the shield: paired seed-level comparisons and the dose-response curve.

Every shield drives the same agents on the same evaluation episodes, so shield ``S`` and the base
shield differ on agent ``i`` only by what ``S`` does: the per-agent differences are paired and the
training variance between agents cancels. Each endpoint (all collisions, those the ego was responsible
for by RSS, speed, return, overrides) is pooled over the densities per agent (the mean of the
per-density values), and its difference from the base shield is summarized over agents with the
paired t-interval of :func:`~safelane.training.reports.seed_stats.paired_t`; a verdict is "lower" or
"higher" only when that interval excludes 0, "tie" otherwise.

Open loop, each source's AUPRC and Brier score of "violation within k" are computed per agent on the
states the base shield's evaluation visits (:mod:`safelane.rl.agent.risk_scoring`) and summarized over
agents the same way. The curve plots collisions avoided against AUPRC; the share of the oracle's gain
is ``avoided(source) / avoided(oracle with the most samples)`` at the same τ, the closed-loop twin of
the predictor report's "share of the persistence-to-oracle AUPRC gap".
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from safelane.core.fileio import write_text_atomic
from safelane.training.reports.seed_stats import PairedDifference, paired_t
from safelane.training.runtime.records import EvaluationRow

ENDPOINTS = ("collision_rate", "responsible_rate", "mean_speed_mps", "mean_return", "overrides_per_episode")
"""Closed-loop endpoints of every shield, pooled over densities per agent."""
PER_1000 = 1000.0
"""Collisions are quoted per this many episodes."""


def split_name(policy: str) -> tuple[str, str]:
    """``"handcrafted/seed0 [oracle:16@0.3]"`` -> ``("handcrafted/seed0", "oracle:16@0.3")``."""
    name, _, shield = policy.partition(" [")
    return name, shield.rstrip("]")


def pooled_by_agent(rows: list[EvaluationRow]) -> dict[str, dict[str, dict[str, float]]]:
    """``{shield: {agent: {endpoint: value}}}``, each the mean over the agent's densities."""
    acc: dict[tuple[str, str], list[EvaluationRow]] = defaultdict(list)
    for r in rows:
        acc[split_name(r.policy)[::-1]].append(r)
    out: dict[str, dict[str, dict[str, float]]] = defaultdict(dict)
    for (shield, agent), rs in acc.items():
        out[shield][agent] = {e: float(np.mean([getattr(r, e) for r in rs])) for e in ENDPOINTS}
    return dict(out)


@dataclass(frozen=True)
class ShieldLine:
    """One shield against the base shield."""

    shield: str
    """Its spec (``handcrafted+oracle:16@0.3``)."""
    source: str | None
    """Its risk source."""
    threshold: float | None
    """Its τ."""
    values: dict[str, float]
    """Mean over agents of each endpoint."""
    differences: dict[str, PairedDifference]
    """Each endpoint's paired difference from the base shield."""
    open_loop: dict[str, PairedDifference]
    """AUPRC and Brier over agents (as differences from 0: their mean and t-interval)."""
    oracle_share: float | None = None
    """Collisions avoided as a share of the best oracle's at the same τ."""

    @property
    def avoided_per_1000(self) -> PairedDifference:
        """Collisions avoided per 1,000 episodes (base minus shield)."""
        d = self.differences["collision_rate"]
        lo, hi = d.ci95
        return PairedDifference(-d.mean * PER_1000, (-hi * PER_1000, -lo * PER_1000), d.base * PER_1000,
                                d.seeds, {"lower": "higher", "higher": "lower"}.get(d.verdict, d.verdict))

    def to_dict(self) -> dict:
        """JSON form."""
        return {"shield": self.shield, "source": self.source, "threshold": self.threshold,
                "values": self.values,
                "differences": {k: v.to_dict() for k, v in self.differences.items()},
                "open_loop": {k: v.to_dict() for k, v in self.open_loop.items()},
                "avoided_per_1000": self.avoided_per_1000.to_dict(), "oracle_share": self.oracle_share}


def compare_shields(rows: list[EvaluationRow], base: str, open_loop: dict[str, dict[str, dict[str, float]]]
                    ) -> list[ShieldLine]:
    """Every shield of ``rows`` but ``base`` against ``base``, paired by agent.

    Args:
        rows: evaluation rows named ``AGENT [SHIELD]``.
        base: the base shield's spec.
        open_loop: ``{source: {agent: {"auprc": …, "brier": …}}}`` on the base shield's visited states.
    """
    from safelane.training.runtime.shield_specs import parse_shield

    by = pooled_by_agent(rows)
    agents = sorted(by[base])
    lines = []
    for shield, per_agent in by.items():
        if shield == base:
            continue
        spec = parse_shield(shield)
        values = {e: float(np.mean([per_agent[a][e] for a in agents])) for e in ENDPOINTS}
        diffs = {e: paired_t(np.array([per_agent[a][e] for a in agents]),
                             np.array([by[base][a][e] for a in agents])) for e in ENDPOINTS}
        scores = open_loop.get(spec.source or "", {})
        ol = {m: paired_t(np.array([scores[a][m] for a in agents]), np.zeros(len(agents)))
              for m in ("auprc", "brier") if scores and all(a in scores for a in agents)}
        lines.append(ShieldLine(shield, spec.source, spec.threshold, values, diffs, ol))
    return _with_oracle_share(lines)


def _oracle_samples(source: str | None) -> int | None:
    prefix, _, value = (source or "").partition(":")
    return int(value) if prefix == "oracle" else None


def _with_oracle_share(lines: list[ShieldLine]) -> list[ShieldLine]:
    """Set each line's share of the gain of the oracle with the most samples at its τ."""
    best: dict[float | None, ShieldLine] = {}
    for line in lines:
        n = _oracle_samples(line.source)
        if n is not None and (line.threshold not in best or n > _oracle_samples(best[line.threshold].source)):
            best[line.threshold] = line
    out = []
    for line in lines:
        oracle = best.get(line.threshold)
        gain = oracle.avoided_per_1000.mean if oracle is not None else math.nan
        share = line.avoided_per_1000.mean / gain if oracle is not None and gain > 0 else None
        out.append(ShieldLine(line.shield, line.source, line.threshold, line.values, line.differences,
                              line.open_loop, share))
    return out


def _interval(d: PairedDifference, digits: int = 1, scale: float = 1.0) -> str:
    mean, lo, hi = (x * scale + 0.0 for x in (d.mean, *d.ci95))  # + 0.0: no "-0.0"
    return f"{mean:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def markdown(lines: list[ShieldLine], base: str, base_values: dict[str, float], agents: int, episodes: int,
             headline: float | None) -> str:
    """The report: the headline τ's table (sorted by AUPRC), then every line (the τ fronts)."""
    head = ["# What each risk source buys behind the shield\n",
            f"{agents} agents, {episodes} evaluation episodes each per shield (the same episodes for "
            f"every shield), against `{base}`: collisions {base_values['collision_rate'] * PER_1000:.1f} per "
            f"1,000 episodes (ego-responsible {base_values['responsible_rate'] * PER_1000:.1f}), speed "
            f"{base_values['mean_speed_mps']:.2f} m/s. Differences are paired by agent, mean [95 % "
            "t-interval over agents]; `lower`/`higher` only where the interval excludes 0. AUPRC and Brier "
            "of \"violation (rule or collision) within k\" on the base shield's visited states.\n"]
    table = ["| shield | AUPRC | Brier | collisions avoided /1000 ep | Δ collisions | Δ ego-responsible "
             "| speed | overrides/ep | Δ return | share of oracle's gain |",
             "|---|---|---:|---|---|---|---:|---:|---|---:|"]

    def row(line: ShieldLine) -> str:
        d = line.differences
        auprc = _level(line.open_loop["auprc"]) if "auprc" in line.open_loop else "-"
        brier = f"{line.open_loop['brier'].mean:.4f}" if "brier" in line.open_loop else "-"
        speed = line.values["mean_speed_mps"] / base_values["mean_speed_mps"]
        share = f"{round(line.oracle_share, 2) + 0.0:.2f}" if line.oracle_share is not None else "-"
        return (f"| `{line.shield}` | {auprc} | {brier} | {_interval(line.avoided_per_1000)} "
                f"({line.avoided_per_1000.verdict}) | {_relative(d['collision_rate'])} "
                f"| {_relative(d['responsible_rate'])} | {speed:.1%} | "
                f"{line.values['overrides_per_episode']:.2f} | {_interval(d['mean_return'])} | {share} |")

    order = sorted(lines, key=lambda ln: ln.open_loop["auprc"].mean if "auprc" in ln.open_loop else -1.0)
    out = head
    if headline is not None:
        out += [f"## τ = {headline:g}\n", *table, *[row(ln) for ln in order if ln.threshold == headline], ""]
    out += ["## Every shield (the τ fronts)\n", *table,
            *[row(ln) for ln in sorted(lines, key=lambda ln: (ln.source or "", ln.threshold or 0.0))], ""]
    out += ["`Δ collisions` and `Δ ego-responsible`: relative to the base shield, the interval divided by "
            "its mean. `speed`: the shield's mean speed as a share of the base's. `share of oracle's gain`: "
            "collisions avoided over those the oracle with the most samples avoids at the same τ.", ""]
    return "\n".join(out)


def _level(d: PairedDifference) -> str:
    """A mean over agents and its t-interval, unsigned (an AUPRC)."""
    lo, hi = d.ci95
    return f"{d.mean:.3f} [{lo:.3f}, {hi:.3f}]" if math.isfinite(d.mean) else "undefined (no violations)"


def _relative(d: PairedDifference) -> str:
    lo, hi = d.relative_ci95
    if math.isnan(d.relative):
        return "-"
    return f"{d.relative:+.0%} [{lo:+.0%}, {hi:+.0%}] {d.verdict}"


def write_shield_report(lines: list[ShieldLine], out: Path, base: str, base_values: dict[str, float],
                        agents: int, episodes: int, headline: float | None) -> None:
    """shields.md, shields.json, curve.png and fronts.png in ``out``."""
    write_text_atomic(out / "shields.md", markdown(lines, base, base_values, agents, episodes, headline))
    report = {"base": base, "base_values": base_values, "agents": agents, "episodes": episodes,
              "headline_threshold": headline, "shields": [ln.to_dict() for ln in lines]}
    write_text_atomic(out / "shields.json", json.dumps(_json_safe(report), indent=2, allow_nan=False) + "\n")
    from safelane.training.reports.plots import shield_curve, shield_fronts

    if any("auprc" in ln.open_loop for ln in lines):
        shield_curve([ln for ln in lines if ln.threshold == headline or headline is None], out / "curve.png",
                     base, agents)
    predictive = [ln for ln in lines if ln.threshold is not None]
    if predictive:
        shield_fronts(predictive, base_values, out / "fronts.png", base)


def _json_safe(value):
    """``value`` with every NaN or infinity as None (strict JSON: an undefined AUPRC is null)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_comparison(rows: list[EvaluationRow], out: Path, base: str, episodes: int) -> None:
    """``evaluate --shield A --shield B …``: every shield against the first (no open-loop scores)."""
    lines = compare_shields(rows, base, {})
    base_rows = list(pooled_by_agent(rows)[base].values())
    base_values = {e: float(np.mean([v[e] for v in base_rows])) for e in ENDPOINTS}
    write_shield_report(lines, out, base, base_values, len(base_rows), episodes, None)
