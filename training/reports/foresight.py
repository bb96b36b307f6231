"""Foresight that ranks the alternatives: the share of the oracle's gain, and the metric that predicts it.

A shield report with a labelling oracle (``shield-report --labeller oracle:N``) scores every source on
the base shield's visited states three ways besides the executed action's AUPRC
(:mod:`safelane.shield.scoring`): the **counterfactual AUPRC** (every allowed candidate against the
oracle's probability), and the **shield regret** at each τ (the oracle's risk of the action the
source's shield would execute, minus the least oracle risk among the allowed actions). This module
writes ``foresight.md`` and ``foresight.json``:

- each line's **share of the oracle's gain** ``avoided(source) / avoided(oracle)`` with its paired
  Fieller interval over agents (the oracle with the most samples at the headline τ);
- the **rank correlation** (Spearman) of each open-loop metric with the collisions each source
  avoids, over the sources at the headline τ, with a percentile-bootstrap interval over agents (each
  replicate resamples the agents and recomputes every source's means). Lower is better for regret and
  Brier, so their sign is flipped: a metric that orders the sources as the closed loop does has ρ = 1.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from safelane.core.fileio import write_text_atomic
from safelane.training.reports.seed_stats import fieller_bounds
from safelane.training.reports.shields import PER_1000, ShieldLine, _json_safe, _oracle_samples

METRICS = (("auprc", "executed-action AUPRC", 1.0), ("cf_auprc", "counterfactual AUPRC", 1.0),
           ("regret", "shield regret (sign flipped)", -1.0), ("brier", "Brier (sign flipped)", -1.0))
"""(key, name, sign) of the open-loop metrics whose ranking of the sources is compared with the closed
loop's."""
BOOTSTRAP = 2000
"""Bootstrap replicates of the rank correlations' intervals."""


def share_interval(source: np.ndarray, oracle: np.ndarray) -> tuple[float, float]:
    """Paired Fieller interval of ``mean(source) / mean(oracle)`` over agents (collisions avoided each).

    >>> lo, hi = share_interval(np.array([8.0, 9.0, 7.0, 8.5]), np.array([10.0, 10.5, 9.0, 10.0]))
    >>> round(lo, 2), round(hi, 2)
    (0.76, 0.88)
    """
    lo, hi = fieller_bounds(np.asarray(source, np.float64), np.asarray(oracle, np.float64))
    return float(lo) + 1.0, float(hi) + 1.0


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN with fewer than 3 finite pairs.

    >>> spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 30.0, 20.0]))
    0.5
    """
    from scipy.stats import rankdata

    keep = np.isfinite(x) & np.isfinite(y)
    if keep.sum() < 3:
        return math.nan
    rx, ry = rankdata(x[keep]), rankdata(y[keep])
    if rx.std() == 0 or ry.std() == 0:
        return math.nan
    return float(np.corrcoef(rx, ry)[0, 1])


def _avoided(line: ShieldLine) -> np.ndarray:
    d = line.differences["collision_rate"]
    return (np.array(d.b_values) - np.array(d.a_values)) * PER_1000


def oracle_line(lines: list[ShieldLine], headline: float) -> ShieldLine | None:
    """The line of the oracle with the most samples at the headline τ (None without one)."""
    oracles = [ln for ln in lines if _oracle_samples(ln.source) is not None and ln.threshold == headline
               and not ln.shield.endswith("@recorded")]
    return max(oracles, key=lambda ln: _oracle_samples(ln.source), default=None)


def shares(lines: list[ShieldLine], headline: float) -> list[dict]:
    """Each line at the headline τ or at its recorded τ: avoided, share of the oracle's, and intervals."""
    oracle = oracle_line(lines, headline)
    out = []
    for line in lines:
        if line.threshold != headline and not line.shield.endswith("@recorded"):
            continue
        avoided = line.avoided_per_1000
        row = {"shield": line.shield, "source": line.source, "threshold": line.threshold,
               "avoided_per_1000": avoided.mean, "avoided_ci95": list(avoided.ci95),
               "responsible": line.differences["responsible_rate"].to_dict(),
               "speed": line.values["mean_speed_mps"], "open_loop": {
                   m: line.open_loop[m].mean for m, _, _ in METRICS if m in line.open_loop}}
        if oracle is not None and oracle.agents == line.agents:
            row["share"] = avoided.mean / oracle.avoided_per_1000.mean \
                if oracle.avoided_per_1000.mean > 0 else math.nan
            row["share_ci95"] = list(share_interval(_avoided(line), _avoided(oracle)))
        out.append(row)
    return out


def correlations(lines: list[ShieldLine], headline: float, seed: int = 0) -> dict[str, dict]:
    """Spearman ρ of each open-loop metric with collisions avoided over the sources at the headline τ."""
    at = [ln for ln in lines if ln.threshold == headline and not ln.shield.endswith("@recorded")]
    if not at:
        return {}
    agents = len(at[0].agents)
    avoided = np.stack([_avoided(ln) for ln in at])                          # (sources, agents)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, agents, size=(BOOTSTRAP, agents))
    out = {}
    for key, name, sign in METRICS:
        have = [i for i, ln in enumerate(at) if key in ln.open_loop]
        if len(have) < 3:
            continue
        values = sign * np.stack([np.array(at[i].open_loop[key].a_values) for i in have])
        rho = spearman(np.nanmean(values, axis=1), avoided[have].mean(axis=1))
        boot = np.array([spearman(np.nanmean(values[:, d], axis=1), avoided[have][:, d].mean(axis=1))
                         for d in draws])
        boot = boot[np.isfinite(boot)]
        lo, hi = (np.percentile(boot, [2.5, 97.5]) if len(boot) else (math.nan, math.nan))
        out[key] = {"metric": name, "rho": rho, "ci95": [float(lo), float(hi)], "sources": len(have),
                    "names": [at[i].source for i in have]}
    return out


def write_foresight(lines: list[ShieldLine], out: Path, headline: float, labeller: str, every: int) -> dict:
    """``foresight.md`` and ``foresight.json`` in ``out``; returns the JSON's content."""
    report = {"headline_threshold": headline, "labeller": labeller, "labelled_every": every,
              "oracle": getattr(oracle_line(lines, headline), "shield", None),
              "shares": shares(lines, headline), "correlations": correlations(lines, headline)}
    text = json.dumps(_json_safe(report), indent=2, allow_nan=False) + "\n"
    write_text_atomic(out / "foresight.json", text)
    write_text_atomic(out / "foresight.md", markdown(report))
    return report


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, spec)


def markdown(report: dict) -> str:
    """The foresight report: shares of the oracle's gain, then the metrics' rank correlations."""
    oracle = f"`{report['oracle']}`'s" if report["oracle"] else "the oracle's (none in this report: no share)"
    out = ["# Foresight: the share of the oracle's gain, and which open-loop metric predicts it\n",
           f"Shares of {oracle} collisions avoided at τ = {report['headline_threshold']:g} "
           "(paired Fieller interval over agents); `@recorded` lines at the τ their artifact recorded on its "
           f"validation windows. Open-loop metrics on the base shield's visited states, every "
           f"{report['labelled_every']}th step labelled by `{report['labeller']}` (its risk of every "
           "candidate): counterfactual AUPRC over the allowed candidates, shield regret per labelled "
           "step.\n",
           "| shield | avoided /1000 ep | share of the oracle's gain | Δ ego-responsible | AUPRC | "
           "cf AUPRC | regret |", "|---|---|---|---|---:|---:|---:|"]
    for row in sorted(report["shares"], key=lambda r: r["avoided_per_1000"]):
        lo, hi = row["avoided_ci95"]
        slo, shi = row.get("share_ci95") or (None, None)
        share = f"{_fmt(row.get('share'), '.2f')} [{_fmt(slo, '.2f')}, {_fmt(shi, '.2f')}]" \
            if "share" in row else "-"
        resp = row["responsible"]
        rlo, rhi = resp["ci95"]
        ol = row["open_loop"]
        out.append(f"| `{row['shield']}` | {row['avoided_per_1000']:+.1f} [{lo:+.1f}, {hi:+.1f}] | "
                   f"{share} | {resp['mean'] * PER_1000:+.1f} [{rlo * PER_1000:+.1f}, "
                   f"{rhi * PER_1000:+.1f}] /1000 {resp['verdict']} | {_fmt(ol.get('auprc'), '.3f')} | "
                   f"{_fmt(ol.get('cf_auprc'), '.3f')} | {_fmt(ol.get('regret'), '.4f')} |")
    out += ["", "## Which open-loop metric ranks the sources as the closed loop does\n",
            "| metric | Spearman ρ with collisions avoided | 95 % bootstrap over agents | sources |",
            "|---|---:|---|---:|"]
    for entry in report["correlations"].values():
        lo, hi = entry["ci95"]
        out.append(f"| {entry['metric']} | {_fmt(entry['rho'], '+.2f')} | [{_fmt(lo, '+.2f')}, "
                   f"{_fmt(hi, '+.2f')}] | {entry['sources']} |")
    return "\n".join(out) + "\n"
