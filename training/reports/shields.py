"""What a risk source buys behind the shield: paired seed-level comparisons and the dose-response curve.

Every shield drives the same agents on the same evaluation episodes, so shield ``S`` and the base
shield differ on agent ``i`` only by what ``S`` does: the per-agent differences are paired and the
training variance between agents cancels. Each endpoint (all collisions, those the ego was responsible
for by RSS, speed, return, overrides) is pooled over the densities per agent (the mean of the
per-density values), and its difference from the base shield is summarized over agents with the
paired t-interval of :func:`~safelane.training.reports.seed_stats.paired_t`; a verdict is "lower" or
"higher" only when that interval excludes 0, "tie" otherwise, "undecided" (with the reason) where no
interval can be made. Relative changes use the paired Fieller interval. The intervals hold conditional on
the evaluation episodes (every agent drives the same ones). ``shields.json`` keeps each comparison's
per-agent values (``a``, ``b``, in the order of ``agents``), so :func:`~.seed_stats.recompute` makes any
interval again from the file alone.

Open loop, each source's AUPRC and Brier score of "violation within k" are computed per agent on the
states the base shield's evaluation visits (:mod:`safelane.shield.scoring`) and summarized over
agents the same way. The curve plots collisions avoided against AUPRC; the share of the oracle's gain
is ``avoided(source) / avoided(oracle with the most samples)`` at the same τ, the closed-loop twin of
the predictor report's "share of the persistence-to-oracle AUPRC gap".
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from safelane.core.fileio import write_text_atomic
from safelane.training.reports.episode_pairs import EPISODE_CONDITIONING, EPISODE_METHOD
from safelane.training.reports.seed_stats import (
    CONDITIONING,
    METHOD,
    RELATIVE_METHOD,
    PairedDifference,
    holm,
    paired_t,
)
from safelane.training.runtime.records import EpisodeRow, EvaluationRow

ENDPOINTS = ("collision_rate", "responsible_rate", "mean_speed_mps", "mean_return", "overrides_per_episode")
"""Closed-loop endpoints of every shield, pooled over densities per agent."""
PER_1000 = 1000.0
"""Collisions are quoted per this many episodes."""
FAMILIES = {"safety": ("collision_rate", "responsible_rate"),
            "cost": ("mean_speed_mps", "mean_return", "overrides_per_episode")}
"""The report's families: each endpoint group over every shield at the headline τ (every shield when no τ
is the headline), Holm-adjusted within it. Every other line (the other τ's fronts) is exploratory."""
PAIRINGS = {
    "agent": "Differences are paired by agent, mean [95 % t-interval over agents]",
    "episode": ("Differences are paired by episode (the same environment seed and order behind every "
                "shield), mean [95 % interval over episodes, stratified by density: Agresti–Min for "
                "collisions, Welch–Satterthwaite t for the rest]"),
}
"""What a report's differences are paired by, as its text says."""
PROVENANCE = ("pre-specified", "post-hoc")
"""``pre-specified``: the τ's were stated before this run (the command line is the record);
``post-hoc``: chosen after seeing results of these agents or episodes (``--post-hoc``)."""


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
        traffic = [r.traffic for r in rs]
        if len(set(traffic)) != len(traffic):
            raise ValueError(f"agent {agent!r} appears twice behind {shield or 'its own shield'} (two runs "
                             "with agents of one name?): each agent must be named once")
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
    agents: tuple[str, ...] = ()
    """The agents, in the order of every comparison's per-agent values."""
    adjusted: dict[str, str] = field(default_factory=dict)
    """Holm-adjusted verdict of each endpoint, for a line in a family (:data:`FAMILIES`); empty for an
    exploratory line."""

    @property
    def avoided_per_1000(self) -> PairedDifference:
        """Collisions avoided per 1,000 episodes (base minus shield)."""
        d = self.differences["collision_rate"]
        lo, hi = d.ci95
        changes = {"mean": -d.mean * PER_1000, "ci95": (-hi * PER_1000, -lo * PER_1000),
                   "base": d.base * PER_1000,
                   "verdict": {"lower": "higher", "higher": "lower"}.get(d.verdict, d.verdict),
                   "a_values": tuple(x * PER_1000 for x in d.b_values),
                   "b_values": tuple(x * PER_1000 for x in d.a_values)}
        if hasattr(d, "centre"):  # an interval paired by episode keeps its kind (its method, its p-value)
            changes |= {"centre": -d.centre * PER_1000, "se": d.se * PER_1000}
        return replace(d, **changes)

    def to_dict(self) -> dict:
        """JSON form."""
        return {"shield": self.shield, "source": self.source, "threshold": self.threshold,
                "values": self.values,
                "differences": {k: v.to_dict() for k, v in self.differences.items()},
                "open_loop": {k: v.to_dict() for k, v in self.open_loop.items()},
                "avoided_per_1000": self.avoided_per_1000.to_dict(), "oracle_share": self.oracle_share,
                "agents": list(self.agents), "family": "confirmatory" if self.adjusted else "exploratory",
                "holm_verdicts": self.adjusted}


def compare_shields(rows: list[EvaluationRow], base: str, open_loop: dict[str, dict[str, dict[str, float]]],
                    headline: float | None = None, recorded: dict[str, float] | None = None
                    ) -> list[ShieldLine]:
    """Every shield of ``rows`` but ``base`` against ``base``, paired by agent.

    Args:
        rows: evaluation rows named ``AGENT [SHIELD]``.
        base: the base shield's spec.
        open_loop: ``{source: {agent: {"auprc": …, "brier": …}}}`` on the base shield's visited states.
        headline: the headline τ: its lines form the Holm families (:data:`FAMILIES`); None: every line.
        recorded: the τ of each ``SOURCE@recorded`` shield's source (its artifact's).
    """
    by = pooled_by_agent(rows)
    agents = sorted(by[base])
    lines = []
    for shield, per_agent in by.items():
        if shield == base:
            continue
        values = {e: float(np.mean([per_agent[a][e] for a in agents])) for e in ENDPOINTS}
        diffs = {e: paired_t(np.array([per_agent[a][e] for a in agents]),
                             np.array([by[base][a][e] for a in agents])) for e in ENDPOINTS}
        lines.append(_line(shield, values, diffs, open_loop, agents, recorded))
    return _with_holm(_with_oracle_share(lines), headline)


def _line(shield: str, values: dict[str, float], differences: dict[str, PairedDifference],
          open_loop: dict[str, dict[str, dict[str, float]]], agents: list[str],
          recorded: dict[str, float] | None) -> ShieldLine:
    """One shield's line: its τ (an ``@recorded`` one from ``recorded``) and its source's open-loop scores."""
    from safelane.shield.specs import parse_shield

    spec = parse_shield(shield)
    threshold = (recorded or {}).get(spec.source) if spec.recorded else spec.threshold
    ol = _open_loop(open_loop.get(spec.source or "", {}), agents, threshold)
    return ShieldLine(shield, spec.source, threshold, values, differences, ol, agents=tuple(agents))


def _open_loop(scores: dict[str, dict[str, float]], agents: list[str], threshold: float | None
               ) -> dict[str, PairedDifference]:
    """A source's open-loop scores over agents (mean and t-interval; one agent: its value, no interval)."""
    keys = {m: m for m in ("auprc", "brier", "cf_auprc")}
    if threshold is not None:
        keys["regret"] = f"regret@{threshold:g}"
    return {m: paired_t(np.array([scores[a][k] for a in agents]), np.zeros(len(agents)))
            for m, k in keys.items() if scores and all(k in scores.get(a, {}) for a in agents)}


def compare_by_episode(episodes: list[EpisodeRow], base: str,
                       open_loop: dict[str, dict[str, dict[str, float]]] | None = None,
                       headline: float | None = None, recorded: dict[str, float] | None = None
                       ) -> list[ShieldLine]:
    """Every shield but ``base`` against ``base``, paired by episode slot (:mod:`.episode_pairs`).

    The comparison one policy can have; with several agents, their episodes are strata beside the
    densities (the intervals then hold conditional on these agents). Arguments as :func:`compare_shields`,
    ``episodes`` the rows of ``episodes.csv``.
    """
    from safelane.training.reports.episode_pairs import by_episode, pooled_values

    values = pooled_values(episodes, ENDPOINTS)
    agents = sorted({r.policy for r in episodes})
    lines = [_line(shield, values[shield], diffs, open_loop or {}, agents, recorded)
             for shield, diffs in by_episode(episodes, base, ENDPOINTS).items()]
    return _with_holm(_with_oracle_share(lines), headline)


def _with_holm(lines: list[ShieldLine], headline: float | None) -> list[ShieldLine]:
    """Each family's Holm-adjusted verdicts on its lines (those at the headline τ, or all)."""
    members = [i for i, ln in enumerate(lines) if headline is None or ln.threshold == headline]
    adjusted: dict[int, dict[str, str]] = {i: {} for i in members}
    for endpoints in FAMILIES.values():
        cells = [(i, e) for i in members for e in endpoints]
        for (i, e), word in zip(cells, holm([lines[i].differences[e] for i, e in cells]), strict=True):
            adjusted[i][e] = word
    return [replace(ln, adjusted=adjusted[i]) if i in adjusted else ln for i, ln in enumerate(lines)]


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
        out.append(replace(line, oracle_share=share))
    return out


def _interval(d: PairedDifference, digits: int = 1, scale: float = 1.0) -> str:
    if d.verdict == "undecided":
        return f"undecided: {d.reason}"
    mean, lo, hi = (x * scale + 0.0 for x in (d.mean, *d.ci95))  # + 0.0: no "-0.0"
    return f"{mean:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def markdown(lines: list[ShieldLine], base: str, base_values: dict[str, float], agents: int, episodes: int,
             headline: float | None, provenance: str = "pre-specified", pairing: str = "agent") -> str:
    """The report: the headline τ's table (sorted by AUPRC), then every line (the τ fronts)."""
    where = f"the shields at τ = {headline:g}" if headline is not None else "every shield"
    taus = sorted({ln.threshold for ln in lines if ln.threshold is not None})
    families = (f"Families: {where} on collisions (all and ego-responsible), and on cost (speed, return, "
                "overrides), each Holm-adjusted (family-wise 5 %; `Holm:` beside the unadjusted verdict); "
                "every other line is exploratory (unadjusted). ")
    if taus:
        families += (f"Thresholds τ = {', '.join(f'{t:g}' for t in taus)}: **{provenance}**" +
                     (" (stated before this run)." if provenance == "pre-specified" else
                      " (chosen after seeing results of these agents or episodes): no verdict here is "
                      "confirmatory."))
    head = ["# What each risk source buys behind the shield\n",
            f"{agents} agent{'' if agents == 1 else 's'}, {episodes} evaluation episodes each per shield "
            f"(the same episodes for every shield), against `{base}`: collisions "
            f"{base_values['collision_rate'] * PER_1000:.1f} per 1,000 episodes (ego-responsible "
            f"{base_values['responsible_rate'] * PER_1000:.1f}), speed "
            f"{base_values['mean_speed_mps']:.2f} m/s. {PAIRINGS[pairing]}; `lower`/`higher` only where the "
            "interval excludes 0, `undecided` where no interval can be made. AUPRC and Brier of \"violation "
            "(rule or collision) within k\" on the base shield's visited states. Every interval is "
            f"{CONDITIONING if pairing == 'agent' else EPISODE_CONDITIONING}.\n", families + "\n"]
    table = ["| shield | AUPRC | Brier | collisions avoided /1000 ep | Δ collisions | Δ ego-responsible "
             "| speed | overrides/ep | Δ return | share of oracle's gain |",
             "|---|---|---:|---|---|---|---:|---:|---|---:|"]

    def row(line: ShieldLine) -> str:
        d = line.differences
        auprc = _level(line.open_loop["auprc"]) if "auprc" in line.open_loop else "-"
        brier = f"{line.open_loop['brier'].mean:.4f}" if "brier" in line.open_loop else "-"
        speed = line.values["mean_speed_mps"] / base_values["mean_speed_mps"]
        share = f"{round(line.oracle_share, 2) + 0.0:.2f}" if line.oracle_share is not None else "-"
        holm_of = {e: f" (Holm: {w})" for e, w in line.adjusted.items()}
        return (f"| `{line.shield}` | {auprc} | {brier} | {_interval(line.avoided_per_1000)} "
                f"({line.avoided_per_1000.verdict}) | {_relative(d['collision_rate'])}"
                f"{holm_of.get('collision_rate', '')} | {_relative(d['responsible_rate'])}"
                f"{holm_of.get('responsible_rate', '')} | {speed:.1%}{holm_of.get('mean_speed_mps', '')} | "
                f"{line.values['overrides_per_episode']:.2f}{holm_of.get('overrides_per_episode', '')} | "
                f"{_interval(d['mean_return'])} {d['mean_return'].verdict}{holm_of.get('mean_return', '')} "
                f"| {share} |")

    order = sorted(lines, key=lambda ln: ln.open_loop["auprc"].mean if "auprc" in ln.open_loop else -1.0)
    out = head
    if headline is not None:
        out += [f"## τ = {headline:g}\n", *table, *[row(ln) for ln in order if ln.threshold == headline], ""]
    out += ["## Every shield (the τ fronts)\n", *table,
            *[row(ln) for ln in sorted(lines, key=lambda ln: (ln.source or "", ln.threshold or 0.0))], ""]
    out += ["`Δ collisions` and `Δ ego-responsible`: relative to the base shield, with the paired Fieller "
            "interval of the ratio of the means (`unbounded` where the base's own interval holds 0). "
            "`speed`: the shield's mean speed as a share of the base's. `share of oracle's gain`: "
            "collisions avoided over those the oracle with the most samples avoids at the same τ.", ""]
    return "\n".join(out)


def _level(d: PairedDifference) -> str:
    """A mean over agents and its t-interval, unsigned (an AUPRC)."""
    lo, hi = d.ci95
    if not math.isfinite(d.mean):
        return "undefined (no violations)"
    return f"{d.mean:.3f} [{lo:.3f}, {hi:.3f}]" if math.isfinite(lo) else f"{d.mean:.3f} (no interval)"


def _relative(d: PairedDifference) -> str:
    lo, hi = d.relative_ci95
    if d.verdict == "undecided" or math.isnan(d.relative):
        return "-" if d.verdict != "undecided" else "undecided"
    bounds = f"[{lo:+.0%}, {hi:+.0%}]" if math.isfinite(lo) and math.isfinite(hi) else "[unbounded]"
    return f"{d.relative:+.0%} {bounds} {d.verdict}"


def write_shield_report(lines: list[ShieldLine], out: Path, base: str, base_values: dict[str, float],
                        agents: int, episodes: int, headline: float | None, provenance: str = "pre-specified",
                        pairing: str = "agent", stem: str = "shields") -> None:
    """STEM.md, STEM.json, curve.png and fronts.png in ``out`` (``pairing``: by ``agent`` or ``episode``)."""
    if provenance not in PROVENANCE:
        raise ValueError(f"provenance must be one of {PROVENANCE}, got {provenance!r}")
    write_text_atomic(out / f"{stem}.md", markdown(lines, base, base_values, agents, episodes, headline,
                                                   provenance, pairing))
    method, conditioning = (f"{METHOD} over agents", CONDITIONING) if pairing == "agent" else \
        (EPISODE_METHOD, EPISODE_CONDITIONING)
    report = {"base": base, "base_values": base_values, "agents": agents, "episodes": episodes,
              "headline_threshold": headline, "threshold_provenance": provenance,
              **({} if pairing == "agent" else {"paired_by": pairing}),  # a report by agent reads as it did
              "intervals": {"difference": method, "relative": RELATIVE_METHOD, "conditioning": conditioning,
                            "families": {k: list(v) for k, v in FAMILIES.items()}},
              "shields": [{**ln.to_dict(), "provenance": provenance if ln.threshold is not None else
                           "pre-specified"} for ln in lines]}
    write_text_atomic(out / f"{stem}.json", json.dumps(_json_safe(report), indent=2, allow_nan=False) + "\n")
    if stem != "shields":
        return
    from safelane.training.reports.plots import shield_curve, shield_fronts

    if any("auprc" in ln.open_loop for ln in lines):
        shield_curve([ln for ln in lines if ln.threshold == headline or headline is None], out / "curve.png",
                     base, agents)
    predictive = [ln for ln in lines if ln.threshold is not None]
    if predictive:
        shield_fronts(predictive, base_values, out / "fronts.png", base, agents)


def _json_safe(value):
    """``value`` with every NaN or infinity as None (strict JSON: an undefined AUPRC is null)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def base_values_of(rows: list[EvaluationRow], base: str) -> dict[str, float]:
    """Each endpoint of the base shield: the mean over agents of its per-agent pooled value."""
    per_agent = list(pooled_by_agent(rows)[base].values())
    return {e: float(np.mean([v[e] for v in per_agent])) for e in ENDPOINTS}


def rerender(report: Path, out: Path) -> None:
    """Write a shield report again into ``out`` from its rows alone.

    The rows are the report's ``evaluation.csv`` (every shield behind every agent at every density), its
    ``episodes.csv`` where it has one (the comparisons paired by episode), and the per-agent open-loop
    scores its ``shields.json`` keeps; the base, the headline τ, the episodes
    and the τ's provenance are read from ``shields.json`` too. A report rendered by this code comes out
    byte for byte (``benchmarks/experiments/shield_rerender.py`` compares the files).
    """
    from safelane.core.records import read_json_file
    from safelane.training.runtime.records import read_evaluation_csv

    stored = read_json_file(report / "shields.json", ValueError, "shield report")
    rows = read_evaluation_csv(report / "evaluation.csv")
    open_loop: dict[str, dict[str, dict[str, float]]] = {}
    for line in stored["shields"]:
        for metric, entry in line["open_loop"].items():
            per_agent = open_loop.setdefault(line["source"], {})
            key = f"regret@{line['threshold']:g}" if metric == "regret" else metric
            for agent, value in zip(line["agents"], entry["a"], strict=True):
                per_agent.setdefault(agent, {})[key] = math.nan if value is None else value
    base = stored["base"]
    recorded = {ln["source"]: ln["threshold"] for ln in stored["shields"]
                if ln["shield"].endswith("@recorded")}
    out.mkdir(parents=True, exist_ok=True)
    from safelane.training.runtime.records import EPISODES_FILE, read_episodes_csv

    episodes = read_episodes_csv(report / EPISODES_FILE) if (report / EPISODES_FILE).is_file() else None
    write_paired_reports(rows, out, base, stored["episodes"], episodes, open_loop,
                         stored["headline_threshold"], recorded, stored["threshold_provenance"])


def write_comparison(rows: list[EvaluationRow], out: Path, base: str, episodes: int,
                     provenance: str = "pre-specified", per_episode: list[EpisodeRow] | None = None) -> None:
    """``evaluate --shield A --shield B …``: every shield against the first (no open-loop scores).

    With two or more agents, shields.md pairs by agent and, given ``per_episode``,
    shields-by-episode.md by episode too; with one, shields.md pairs by episode.
    """
    write_paired_reports(rows, out, base, episodes, per_episode, {}, None, None, provenance)


def write_paired_reports(rows: list[EvaluationRow], out: Path, base: str, episodes: int,
                         per_episode: list[EpisodeRow] | None, open_loop: dict, headline: float | None,
                         recorded: dict[str, float] | None, provenance: str = "pre-specified"
                         ) -> list[ShieldLine]:
    """The shield reports of an evaluation: by agent with two or more, by episode always (given its rows).

    Returns the lines of ``shields.md`` (paired by agent, or by episode where there is one agent).
    """
    agents = len(pooled_by_agent(rows)[base])
    by_agent = compare_shields(rows, base, open_loop, headline, recorded) if agents >= 2 else None
    by_episode = None if per_episode is None else compare_by_episode(per_episode, base, open_loop, headline,
                                                                     recorded)
    values = base_values_of(rows, base)
    if by_agent is not None:
        write_shield_report(by_agent, out, base, values, agents, episodes, headline, provenance)
    if by_episode is not None:
        from safelane.training.reports.episode_pairs import pooled_values

        write_shield_report(by_episode, out, base, pooled_values(per_episode, ENDPOINTS)[base], agents,
                            episodes, headline, provenance, "episode",
                            "shields" if by_agent is None else "shields-by-episode")
    if by_agent is None and by_episode is None:  # one agent and no episode rows: the agent report says why
        by_agent = compare_shields(rows, base, open_loop, headline, recorded)
        write_shield_report(by_agent, out, base, values, agents, episodes, headline, provenance)
    return by_agent if by_agent is not None else by_episode
