"""The ``reproduce`` report: the paper's two questions answered with pre-stated, seed-level endpoints.

1. Does ``both`` collide less than ``handcrafted`` (and ``handcrafted`` than ``none``)? Primary
   endpoint: the evaluation collision rate pooled over the densities, paired by seed.
2. Does ``both`` learn faster? Secondary endpoints: the normalized area under the training-return
   curve and the episodes to a fixed return threshold (Fig. 4: every seed, their mean and the
   interval of the mean), with the final return, the per-density rates (Fig. 5), the evaluation
   return and speed.

The endpoints and the decision rule are in :mod:`safelane.training.reports.endpoints` and
docs/reproduce.md; ``report.md`` and ``claims.json`` hold no wall-clock times, so a rerun on the same
machine writes them byte for byte.
"""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.fileio import write_text_atomic
from safelane.rl.agent.evaluation import wilson_interval
from safelane.training.reports import endpoints as ep
from safelane.training.reports.pareto import result_lines
from safelane.training.reports.plots import collision_figure, seed_curves
from safelane.training.reports.seed_stats import (
    CONDITIONING,
    CONFIDENCE,
    RELATIVE_METHOD,
    iqm,
    mean_interval,
    seed_interval,
    t_critical,
)
from safelane.training.runtime.agent_runs import read_metrics
from safelane.training.runtime.records import EvaluationRow, read_rows

VARIANTS = ep.VARIANTS


SEED_RUN = re.compile(r"seed(\d+)")
"""Name of a one-seed run inside a variant's directory (the Ray backend trains each seed apart)."""


def variant_runs(runs: Path, variant: str) -> list[Path]:
    """A variant's train-agent runs, in seed order.

    ``runs/VARIANT`` itself when it holds every seed in one run, else its ``seedK`` runs (the seeds
    trained apart).
    """
    base = Path(runs) / variant
    seeds = sorted((p for p in base.glob("seed*") if SEED_RUN.fullmatch(p.name) and p.is_dir()),
                   key=lambda p: int(p.name[4:])) if base.is_dir() else []
    return [base] if (base / "config.json").exists() or not seeds else seeds


def block_returns(metrics_csv: Path | list[Path], block: int) -> list[dict]:
    """Mean training return per ``block`` episodes, one row per (seed, block), from one or more runs."""
    by_seed: dict[int, list[tuple[int, float, bool]]] = defaultdict(list)
    variant = None
    files = metrics_csv if isinstance(metrics_csv, list) else [metrics_csv]
    for row in (r for f in files for r in read_metrics(f)):
        variant = row["variant"]
        by_seed[row["seed"]].append((row["episode"], row["total_reward"], row["collision"]))
    rows = []
    for seed, eps in by_seed.items():
        eps.sort()
        for start in range(0, len(eps) - block + 1, block):
            chunk = eps[start:start + block]
            rows.append({"variant": variant, "seed": seed, "episode": chunk[-1][0],
                         "mean_return": float(np.mean([r for _, r, _ in chunk])),
                         "collisions": int(sum(c for _, _, c in chunk))})
    return rows


def pooled_collisions(rows: list[EvaluationRow]) -> list[dict]:
    """Evaluation rows pooled over seeds: one row per (variant, density) with a Wilson interval."""
    weighted = ("mean_return", "mean_speed_mps", "lane_changes_per_episode")
    acc: dict[tuple[str, int], dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for r in rows:
        a = acc[(r.policy.split("/")[0], int(r.traffic))]
        a["episodes"] += int(r.episodes)
        a["collisions"] += int(r.collisions)
        for name in weighted:
            a[name] += float(getattr(r, name)) * int(r.episodes)

    def order(key: tuple[str, int]) -> tuple[int, int]:
        return (VARIANTS.index(key[0]) if key[0] in VARIANTS else len(VARIANTS), key[1])

    out = []
    for (variant, traffic) in sorted(acc, key=order):
        a = acc[(variant, traffic)]
        n, c = int(a["episodes"]), int(a["collisions"])
        out.append({"policy": variant, "traffic": traffic, "episodes": n, "collisions": c,
                    "collision_rate": c / n, "collision_ci95": wilson_interval(c, n),
                    **{name: a[name] / n for name in weighted}})
    return out


def write_reproduce_report(out: Path, scale, dataset: str,
                           predictor: dict[str, Any]) -> dict[str, Any]:
    """report.md, claims.json, fig4_learning_curves.png and fig5_collisions.png; returns their paths."""
    block = min(scale.block, scale.episodes)
    curves = {v: block_returns([r / "metrics.csv" for r in variant_runs(out / "agents", v)], block)
              for v in VARIANTS}
    all_rows = read_rows(out / "eval" / "rows.json")
    rows = [r for r in all_rows if r.policy.split("/")[0] in VARIANTS]  # the paper's comparison
    seeds, densities, tables = ep.seed_tables(rows, curves, scale.episodes, block)
    claims = {"protocol": _protocol(block), "scale": asdict(scale),
              **ep.endpoint_claims(seeds, densities, tables),
              "per_density": _per_density(pooled_collisions(rows), tables, densities, len(seeds)),
              "learning": _learning(curves, tables, scale.episodes)}
    pareto = out / "eval" / "pareto.json"  # written by the evaluation stage (with the rule)
    if any(r.policy == "rule" for r in all_rows) and pareto.is_file():
        claims["pareto"] = json.loads(pareto.read_text())
    series = {v: (np.array(sorted({r["episode"] for r in curves[v]})), ep.curve_grid(curves[v], seeds))
              for v in VARIANTS}
    seed_curves(series, out / "fig4_learning_curves.png",
                title=f"Training return per {block} episodes ({_seeds(len(seeds))})",
                ylabel=f"mean return per {block} episodes")
    rule = pooled_collisions([r for r in all_rows if r.policy == "rule"])
    claims["aggregate"] = _aggregate(tables, pooled_collisions(rows) + rule, len(seeds))
    collision_figure(claims["per_density"], rule, claims["aggregate"], out / "fig5_collisions.png",
                     title=f"Collision rate ({_seeds(len(seeds))} x {scale.eval_episodes // len(densities)} "
                           "evaluation episodes per density)")
    artifact = Path(predictor["artifact"])
    shown = artifact.relative_to(out) if artifact.is_relative_to(out) else artifact   # no run-dir prefix
    shown_predictor = {**predictor, "artifact": str(shown)}
    write_text_atomic(out / "report.md", _markdown(scale, dataset, shown_predictor, claims))
    write_text_atomic(out / "claims.json", json.dumps(claims, indent=1) + "\n")
    return {"report": str(out / "report.md"), "claims": str(out / "claims.json"),
            "figures": ["fig4_learning_curves.png", "fig5_collisions.png"]}


FEW_SEEDS = 5
"""Below this many seeds the report says they decide little (t's 97.5 % point is above 2.7)."""


def _seeds(n: int) -> str:
    """``one seed`` or ``8 seeds``."""
    return "one seed" if n == 1 else f"{n} seeds"


def _interval_text() -> str:
    """How the verdicts' intervals are made (as ``seed_stats.paired_effect`` does, at every n)."""
    return (f"{CONFIDENCE:.0%} paired t-interval of the per-seed differences (each seed's densities "
            f"averaged first, so its correlation across densities stays whole); relative changes by the "
            f"{RELATIVE_METHOD} interval of the ratio of the means; {CONDITIONING}")


def _protocol(block: int) -> dict[str, Any]:
    return {"unit": "the seed; seed i of every variant shares its initial weights and evaluation episodes",
            "primary": ep.COLLISIONS.label, "comparisons": [f"{a} vs {b}" for a, b in ep.PAIRS],
            "secondary": ["collision rate per density (both vs handcrafted)"]
            + [e.label for e in ep.SECONDARY],
            "interval": _interval_text(),
            "verdict": "from the interval of a - b only; tie when it holds 0, undecided (with the reason) "
                       "when none can be made; the primary pair Holm-adjusted as one family, the rest "
                       "exploratory",
            "block_episodes": block, "return_threshold": ep.RETURN_THRESHOLD,
            "auc_normalization": [ep.AUC_LOW, ep.AUC_HIGH], "power_for_reduction": ep.DETECT_REDUCTION}


def _per_density(pooled_rows: list[dict], tables: dict, densities: list[int], n_seeds: int) -> list[dict]:
    """Descriptive rows per (variant, density): seed-mean rate, its seed interval, pooled means."""
    out = []
    for r in pooled_rows:
        rates = tables[r["policy"]]["collision_rate"][:, densities.index(r["traffic"])]
        ci = [float(x[0]) for x in mean_interval(rates[:, None], bounds=(0.0, 1.0))] if n_seeds > 1 else None
        out.append({**r, "collision_rate": float(rates.mean()), "collision_ci95": ci,
                    "episode_pooled_wilson95": list(r["collision_ci95"])})
    return out


def _aggregate(tables: dict, pooled_rows: list[dict], n_seeds: int) -> list[dict]:
    """Per policy, the collision rate over all densities by three estimators, each with its interval.

    ``mean`` comes with the t-interval of the per-seed means and ``iqm`` (rliable's interquartile mean
    over seed x density values) with a whole-seed bootstrap interval (None with one seed); ``pooled`` is
    collisions / episodes with the Wilson
    interval, which treats every episode as independent (the only interval the scripted rule has).
    """
    out = []
    for policy in [*VARIANTS, "rule"]:
        mine = [r for r in pooled_rows if r["policy"] == policy]
        if not mine:
            continue
        n, c = sum(r["episodes"] for r in mine), sum(r["collisions"] for r in mine)
        row = {"policy": policy, "seeds": n_seeds if policy in tables else None, "pooled": c / n,
               "pooled_wilson95": list(wilson_interval(c, n))}
        if policy in tables:
            rates = tables[policy]["collision_rate"]
            many = n_seeds > 1
            row.update(mean=float(rates.mean()), iqm=iqm(rates),
                       mean_ci95=[float(x[0]) for x in mean_interval(rates.mean(axis=1)[:, None])]
                       if many else None,
                       iqm_ci95=list(seed_interval(rates, iqm)) if many else None)
        out.append(row)
    return out


def _learning(curves: dict[str, list[dict]], tables: dict, episodes: int) -> dict[str, Any]:
    out = {}
    for v in VARIANTS:
        steps = tables[v]["episodes_to_threshold"][:, 0]
        out[v] = {"final_return": float(tables[v]["final_return"].mean()),
                  "learning_auc": float(tables[v]["learning_auc"].mean()),
                  "episodes_to_threshold": float(steps.mean()),
                  "seeds_not_reaching_threshold": int((steps > episodes).sum()),
                  "training_collisions_per_seed": sum(r["collisions"] for r in curves[v]) / len(steps)}
    return out


def _markdown(scale, dataset: str, predictor: dict[str, Any], claims: dict[str, Any]) -> str:
    s, n = predictor["summary"], len(claims["seeds"])
    lines = ["# Reproduction of Baheri et al., safe DDQN with handcrafted and learned safety", "",
             f"Scale: {json.dumps(asdict(scale))}.", "",
             f"Data: `{dataset}` (greedy shielded rollouts of handcrafted/seed0). Predictor: "
             f"`{predictor['artifact']}` ({predictor['epochs']} epochs, "
             f"{predictor['windows']['train']:,} training windows). {predictor_headline(s)}", "",
             *_protocol_markdown(claims, n)]
    if "note" in claims:
        lines += ["", f"**{claims['note']}.** The tables below describe this run only.", ""]
    else:
        lines += _comparisons_markdown(claims)
    lines += _descriptive_markdown(claims, n, scale.episodes)
    if "pareto" in claims:
        lines += _pareto_markdown(claims["pareto"])
    lines += ["", "## Reruns", "",
              "Same commit, seeds, CPU kind and thread settings: this report, claims.json, the figures, "
              "the metrics, checkpoint arrays and evaluation rows are byte-identical (files that record "
              "when or how long, such as stages.json, dataset manifests and the predictor artifact's "
              "metadata, differ in those fields only). Another CPU kind rounds floating-point sums "
              "differently and the training diverges: per-seed numbers change, and only verdicts whose "
              "seed-level intervals are clear of zero should be expected to hold. A tie says these seeds "
              "cannot tell, not that there is no effect."]
    return "\n".join(lines) + "\n"


BASELINES = {"persistence": "persistence", "constant_velocity": "constant velocity", "idm": "IDM"}
"""The physics baselines of the predictor's report: summary key prefix -> name."""


def predictor_headline(summary: dict[str, Any]) -> str:
    """The predictor's test scores against the strongest baseline on each metric (and the oracle's limit).

    >>> predictor_headline({"model_ade_m": 6.2, "persistence_ade_m": 8.9, "constant_velocity_ade_m": 6.6,
    ...                     "model_auprc_within_k": 0.787, "persistence_auprc_within_k": 0.769,
    ...                     "constant_velocity_auprc_within_k": 0.344})
    'Test ADE model 6.20 m vs 6.60 m for constant velocity, the best baseline; violation-within-k AUPRC \
model 0.787 vs 0.769 for persistence, the best baseline.'
    """
    def best(metric: str, pick) -> str:
        scores = {name: _number(summary.get(f"{key}_{metric}")) for key, name in BASELINES.items()}
        scores = {name: value for name, value in scores.items() if math.isfinite(value)}
        if not scores:
            return "(no baseline defined)"
        name = pick(scores, key=scores.get)
        value = f"{scores[name]:.2f} m" if metric == "ade_m" else f"{scores[name]:.3f}"
        return f"{value} for {name}, the best baseline"

    model_auprc = _number(summary.get("model_auprc_within_k"))
    if not math.isfinite(model_auprc):
        return (f"Test ADE model {summary['model_ade_m']:.2f} m vs {best('ade_m', min)}; violation-within-k "
                "AUPRC undefined (no positive windows in the test split).")
    text = (f"Test ADE model {summary['model_ade_m']:.2f} m vs {best('ade_m', min)}; violation-within-k "
            f"AUPRC model {model_auprc:.3f} vs {best('auprc_within_k', max)}")
    oracle = _number(summary.get("oracle_auprc_within_k"))
    if math.isfinite(oracle):
        text += f"; the oracle's limit {oracle:.3f}"
    return text + "."


def _number(value: Any) -> float:
    """A summary value as a float (null, as strict JSON writes NaN, is NaN)."""
    return math.nan if value is None else float(value)


def _pareto_markdown(pareto: dict[str, Any]) -> list[str]:
    """Every policy family against the rule: the Pareto table, the causes and the goals (issue 15)."""
    return ["", "## Safety vs speed (every policy and the scripted rule)", "",
            "Pooled over the densities (`all`) and per density, 95 % intervals (over seeds for a trained "
            "variant, over episodes for the rule); `ego responsible`: collisions that were the ego's fault "
            "by RSS (docs/simulator.md). The figure is `eval/pareto.png`.", "", *result_lines(pareto)]


def _protocol_markdown(claims: dict[str, Any], n: int) -> list[str]:
    p = claims["protocol"]
    return ["## Endpoints (stated before the run: docs/reproduce.md)", "",
            f"- Unit of evidence: {p['unit']}; {_seeds(n)} per variant, paired.",
            f"- **Primary**: {p['primary']}, " + " and ".join(f"`{c}`" for c in p["comparisons"]) + ".",
            "- Secondary: " + "; ".join(p["secondary"]) + f" (threshold {p['return_threshold']:.0f}, "
            f"area normalized by returns {p['auc_normalization'][0]:.0f}..{p['auc_normalization'][1]:.0f}, "
            f"{p['block_episodes']}-episode blocks).",
            f"- Intervals: {p['interval']}; verdict {p['verdict']}.", *_few_seeds_line(n)]


def _few_seeds_line(n: int) -> list[str]:
    """A warning that so few seeds can decide only differences far larger than their spread."""
    if not 2 <= n < FEW_SEEDS:
        return []
    return [f"- **{n} seeds decide little**: the interval spans ±{t_critical(n):.1f} "
            "standard errors of the mean difference, so only a difference several times the spread between "
            "seeds gets a verdict; a tie here says these seeds cannot tell (see the power below)."]


def _effect_cells(c: dict[str, Any]) -> tuple[str, str]:
    """The relative change and the difference, each with its interval (``undecided: why`` when none)."""
    if c["verdict"] == "undecided":
        return "—", f"undecided: {c['reason']}"
    lo, hi = c["ci95"]
    bounds = f"[{lo:+.1%}, {hi:+.1%}]" if math.isfinite(lo) and math.isfinite(hi) else \
        "[unbounded: the base's interval holds 0]"
    rel = f"{c['estimate']:+.1%} {bounds}" if math.isfinite(c["estimate"]) else "—"
    dlo, dhi = c["difference_ci95"]
    return rel, f"{c['difference']:+.4g} [{dlo:+.4g}, {dhi:+.4g}]"


def _comparisons_markdown(claims: dict[str, Any]) -> list[str]:
    lines = ["", "## Primary: collisions after training (pooled over densities)", "",
             f"Family: {ep.PRIMARY_FAMILY}; the unadjusted verdict beside. Every other comparison below is "
             f"{ep.EXPLORATORY}. Intervals are {CONDITIONING}.", "",
             "| comparison | a | b | relative change [95 % CI] | difference [95 % CI] | verdict (Holm) "
             "| unadjusted |", "|---|---:|---:|---|---|---|---|"]
    for c in claims["primary"]:
        rel, diff = _effect_cells(c)
        lines.append(f"| {c['a']} vs {c['b']} | {c['a_value']:.4f} | {c['b_value']:.4f} | {rel} | {diff} "
                     f"| **{c['holm_words']}** | {c['words']} |")
    p = claims["power"]
    if p["seeds_for_80_percent"]:
        lines += ["", f"Power: the per-seed difference `both − handcrafted` scatters by {p['paired_sd']:.4f}"
                  f" over seeds; to detect a pre-specified {p['relative_reduction']:.0%} lower rate than "
                  f"handcrafted's "
                  f"{p['baseline']:.4f} (a difference of {p['relative_reduction'] * p['baseline']:.4f}) "
                  f"these {len(claims['seeds'])} seeds give **{p['power_with_these_seeds']:.0%}** power; "
                  f"80 % needs **{p['seeds_for_80_percent']}** seeds (`--seeds N`)."]
    lines += ["", "## Secondary endpoints (exploratory)", "",
              "| endpoint | comparison | stratum | a | b | relative change [95 % CI] | difference [95 % CI] "
              "| verdict |", "|---|---|---|---:|---:|---|---|---|"]
    for c in claims["secondary"]:
        rel, diff = _effect_cells(c)
        lines.append(f"| {c['label']} | {c['a']} vs {c['b']} | {c['stratum']} | {c['a_value']:.4g} | "
                     f"{c['b_value']:.4g} | {rel} | {diff} | {c['words']} |")
    return lines


def _descriptive_markdown(claims: dict[str, Any], n: int, episodes: int) -> list[str]:
    interval = "95 % seed interval" if n > 1 else "one seed, no interval"
    lines = ["", "## Per density (Fig. 5: fig5_collisions.png)", "",
             "Greedy policies; the handcrafted shield active for handcrafted and both (a runtime shield).",
             f"Rate: mean over seeds [{interval}]; the episode-pooled Wilson interval is shown for reference "
             "only (it treats one seed's episodes as independent, so it is too narrow).", "",
             f"| variant | traffic | episodes | rate [{interval}] | Wilson (episodes) | return | speed m/s | "
             "lane changes/ep |", "|---|---:|---:|---|---|---:|---:|---:|"]
    for r in claims["per_density"]:
        ci = f" [{r['collision_ci95'][0]:.3f}, {r['collision_ci95'][1]:.3f}]" if r["collision_ci95"] else ""
        wlo, whi = r["episode_pooled_wilson95"]
        lines.append(f"| {r['policy']} | {r['traffic']} | {r['episodes']} | {r['collision_rate']:.3f}{ci} | "
                     f"[{wlo:.3f}, {whi:.3f}] | {r['mean_return']:.1f} | {r['mean_speed_mps']:.2f} | "
                     f"{r['lane_changes_per_episode']:.2f} |")
    lines += ["", "## Learning (Fig. 4: fig4_learning_curves.png, every seed faintly, the mean and the 95 % "
              "seed interval of the mean)", "",
              f"| variant | final block return | normalized area | episodes to {ep.RETURN_THRESHOLD:.0f} "
              "(mean over seeds) | seeds not reaching it | training collisions per seed |",
              "|---|---:|---:|---:|---:|---:|"]
    for v, r in claims["learning"].items():
        lines.append(f"| {v} | {r['final_return']:.1f} | {r['learning_auc']:.3f} | "
                     f"{r['episodes_to_threshold']:.0f} | {r['seeds_not_reaching_threshold']} | "
                     f"{r['training_collisions_per_seed']:.0f} |")
    return lines
