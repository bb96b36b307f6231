"""The ``reproduce`` report: the paper's two questions answered from the recorded runs.

1. Does ``both`` reach ``handcrafted``'s final return in fewer episodes? (Fig. 4: average training
   return per block of episodes, mean and min-max band over seeds.)
2. Does ``both`` collide less than ``handcrafted`` at every density? (Fig. 5: evaluation collision
   rate per density, seeds pooled, 95 % Wilson intervals.)

With two or more seeds the report also compares the variants seed by seed (paired, stratified
bootstrap: :mod:`safelane.training.seed_stats`) on the collision rate pooled over the densities and
on the normalized area under the learning curve, and states the power of the collision comparison.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.fileio import write_text_atomic
from safelane.rl.agent.evaluation import wilson_interval

from .plots import collision_bars, learning_curve
from .seed_stats import paired_effect, paired_sd, pooled, power, seeds_for_power
from .train_agent import read_metrics

VARIANTS = ("none", "handcrafted", "both")


def block_returns(metrics_csv: Path, block: int) -> list[dict]:
    """Mean training return per ``block`` episodes, one row per (seed, block)."""
    by_seed: dict[int, list[tuple[int, float, bool]]] = defaultdict(list)
    variant = None
    for row in read_metrics(metrics_csv):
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


def pooled_collisions(rows: list[dict]) -> list[dict]:
    """Evaluation rows pooled over seeds: one row per (variant, density) with a Wilson interval."""
    weighted = ("mean_return", "mean_speed_mps", "lane_changes_per_episode")
    acc: dict[tuple[str, int], dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for r in rows:
        a = acc[(r["policy"].split("/")[0], int(r["traffic"]))]
        a["episodes"] += int(r["episodes"])
        a["collisions"] += int(r["collisions"])
        for name in weighted:
            a[name] += float(r[name]) * int(r["episodes"])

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


def episodes_to_reach(curve: list[dict], target: float) -> int | None:
    """First block end where the seed-mean block return reaches ``target`` (None if never)."""
    by_episode: dict[int, list[float]] = defaultdict(list)
    for r in curve:
        by_episode[r["episode"]].append(r["mean_return"])
    for episode in sorted(by_episode):
        if np.mean(by_episode[episode]) >= target:
            return episode
    return None


def compare(pooled: list[dict], a: str, b: str) -> list[dict]:
    """Per density: is ``a``'s collision rate below ``b``'s, and do the intervals separate?"""
    rows = {(r["policy"], r["traffic"]): r for r in pooled}
    out = []
    for traffic in sorted({r["traffic"] for r in pooled}):
        ra, rb = rows.get((a, traffic)), rows.get((b, traffic))
        if ra is None or rb is None:
            continue
        less = ra["collision_rate"] < rb["collision_rate"]
        separated = ra["collision_ci95"][1] < rb["collision_ci95"][0]
        worse = ra["collision_ci95"][0] > rb["collision_ci95"][1]
        verdict = "fewer (intervals separate)" if separated else "more (intervals separate)" if worse \
            else "fewer (intervals overlap)" if less else "not fewer (intervals overlap)"
        out.append({"traffic": traffic, a: ra["collision_rate"], b: rb["collision_rate"], "verdict": verdict})
    return out


WORDS = {"collision_rate": {"lower": "fewer", "higher": "more", "tie": "tie"},
         "learning_auc": {"lower": "slower", "higher": "faster", "tie": "tie"}}
"""How a seed-level verdict is worded for each endpoint."""
DETECT_REDUCTION = 0.2
"""The relative reduction of the collision rate the power is computed for."""


def seed_rates(rows: list[dict], variant: str) -> tuple[list[int], np.ndarray]:
    """Seeds and the ``(seeds, densities)`` collision rates of one variant's evaluation rows."""
    by = {(int(r["policy"].split("seed")[-1]), int(r["traffic"])): r["collisions"] / r["episodes"]
          for r in rows if r["policy"].split("/")[0] == variant}
    seeds, densities = sorted({k[0] for k in by}), sorted({k[1] for k in by})
    return seeds, np.array([[by[(s, d)] for d in densities] for s in seeds])


def seed_level_claims(rows: list[dict], curves: dict[str, list[dict]]) -> dict[str, Any]:
    """Paired seed-level comparisons of the collision rate and the learning-curve area, and power.

    Seed ``i`` of every variant shares its initial weights and its evaluation episodes, so the
    variants are compared seed by seed (:func:`safelane.training.seed_stats.paired_effect`).
    """
    rates = {v: seed_rates(rows, v) for v in VARIANTS}
    seeds = rates["handcrafted"][0]
    out: dict[str, Any] = {"seeds": len(seeds), "comparisons": {}, "power": None}
    if len(seeds) < 2 or any(rates[v][0] != seeds for v in VARIANTS):
        out["note"] = (f"{len(seeds)} seed(s): a seed-level interval needs at least 2 seeds shared by "
                       "every variant; no seed-level verdict")
        return out
    auc = _learning_auc(curves, seeds)
    for a, b in (("both", "handcrafted"), ("handcrafted", "none")):
        for endpoint, values in (("collision_rate", {v: r[1] for v, r in rates.items()}),
                                 ("learning_auc", auc)):
            e = paired_effect(values[a], values[b])
            out["comparisons"][f"{endpoint}: {a} vs {b}"] = {**asdict(e), "words": WORDS[endpoint][e.verdict]}
    hc, both = rates["handcrafted"][1], rates["both"][1]
    sd, base = paired_sd(both, hc), float(pooled(hc))
    target = DETECT_REDUCTION * base
    able = sd > 0 and target > 0
    out["power"] = {"endpoint": "collision_rate: both vs handcrafted", "baseline": base,
                    "relative_reduction": DETECT_REDUCTION, "paired_sd": sd,
                    "power_with_these_seeds": power(len(seeds), target, sd) if able else None,
                    "seeds_for_80_percent": seeds_for_power(target, sd) if able else None}
    return out


def _learning_auc(curves: dict[str, list[dict]], seeds: list[int]) -> dict[str, np.ndarray]:
    """Per variant, ``(seeds, 1)`` areas under the block-return curves, normalized over every curve."""
    from .seed_stats import normalized_auc

    returns = [r["mean_return"] for v in VARIANTS for r in curves[v]]
    low, high = min(returns), max(returns)
    if not high > low:
        high = low + 1.0
    out = {}
    for v in VARIANTS:
        grid = sorted({r["episode"] for r in curves[v]})
        table = {(r["seed"], r["episode"]): r["mean_return"] for r in curves[v]}
        curve = np.array([[table[(s, e)] for e in grid] for s in seeds])
        out[v] = normalized_auc(curve, low, high)[:, None]
    return out


def write_reproduce_report(out: Path, scale, done: dict[str, Any], dataset: str,
                           predictor: dict[str, Any]) -> dict[str, Any]:
    """report.md, fig4_learning_curves.png and fig5_collisions.png; returns what they claim."""
    block = min(scale.block, scale.episodes)
    curves = {v: block_returns(out / "agents" / v / "metrics.csv", block) for v in VARIANTS}
    learning_curve([r for v in VARIANTS for r in curves[v]], out / "fig4_learning_curves.png",
                   title=f"Average training return per {block} episodes ({scale.seeds} seed(s))",
                   ylabel=f"average cumulative reward per {block} episodes")
    rows = json.loads((out / "eval" / "rows.json").read_text())
    pooled = pooled_collisions(rows)
    per_seed = scale.eval_episodes // 5
    collision_bars(pooled, out / "fig5_collisions.png",
                   title=f"Collision rate per density ({per_seed * scale.seeds} episodes per bar)")
    final_hc = _final(curves["handcrafted"])
    reach = {v: episodes_to_reach(curves[v], final_hc) for v in VARIANTS}
    claims = {"both_vs_handcrafted": compare(pooled, "both", "handcrafted"),
              "episodes_to_reach_handcrafted_final_return": reach,
              "final_block_return": {v: _final(curves[v]) for v in VARIANTS},
              "training_collisions_per_seed": {v: sum(r["collisions"] for r in curves[v]) / scale.seeds
                                               for v in VARIANTS},
              "seed_level": seed_level_claims(rows, curves)}
    write_text_atomic(out / "report.md", _markdown(scale, done, dataset, predictor, pooled, claims))
    write_text_atomic(out / "claims.json", json.dumps(claims, indent=1) + "\n")
    return {"report": str(out / "report.md"), "figures": ["fig4_learning_curves.png", "fig5_collisions.png"]}


def _final(curve: list[dict]) -> float:
    last = max(r["episode"] for r in curve)
    return float(np.mean([r["mean_return"] for r in curve if r["episode"] == last]))


def _markdown(scale, done, dataset, predictor, pooled, claims) -> str:
    s = predictor["summary"]
    lines = ["# Reproduction of Baheri et al., safe DDQN with handcrafted and learned safety", "",
             f"Scale: {json.dumps(asdict(scale))}.", "",
             f"Data: `{dataset}` (greedy shielded rollouts of handcrafted/seed0). Predictor: "
             f"`{predictor['artifact']}` (sha256 `{predictor['sha256'][:16]}…`, {predictor['epochs']} "
             f"epochs, {predictor['windows']['train']:,} training windows). Test ADE model "
             f"{s['model_ade_m']:.2f} m vs "
             f"constant velocity {s['constant_velocity_ade_m']:.2f} m; violation-within-k AUPRC "
             f"{s['model_auprc_within_k']:.3f} vs {s['constant_velocity_auprc_within_k']:.3f}.", "",
             "## Learning speed (Fig. 4: fig4_learning_curves.png)", "",
             "| variant | final block return | episodes to reach handcrafted's final return | "
             "training collisions per seed |", "|---|---:|---:|---:|"]
    for v in VARIANTS:
        reach = claims["episodes_to_reach_handcrafted_final_return"][v]
        lines.append(f"| {v} | {claims['final_block_return'][v]:.1f} | {reach if reach else 'not reached'} | "
                     f"{claims['training_collisions_per_seed'][v]:.0f} |")
    lines += ["", "## Collisions after training (Fig. 5: fig5_collisions.png)", "",
              "Greedy policies; the handcrafted shield active for handcrafted and both (a runtime shield).",
              "", "| variant | traffic | episodes | collisions | rate [95 % CI] | return | speed m/s | "
              "lane changes/ep |", "|---|---:|---:|---:|---|---:|---:|---:|"]
    for r in pooled:
        lo, hi = r["collision_ci95"]
        lines.append(f"| {r['policy']} | {r['traffic']} | {r['episodes']} | {r['collisions']} | "
                     f"{r['collision_rate']:.3f} [{lo:.3f}, {hi:.3f}] | {r['mean_return']:.1f} | "
                     f"{r['mean_speed_mps']:.2f} | {r['lane_changes_per_episode']:.2f} |")
    lines += ["", "### both vs handcrafted, per density", "", "| traffic | both | handcrafted | verdict |",
              "|---:|---:|---:|---|"]
    for c in claims["both_vs_handcrafted"]:
        lines.append(f"| {c['traffic']} | {c['both']:.3f} | {c['handcrafted']:.3f} | {c['verdict']} |")
    lines += _seed_level_markdown(claims["seed_level"])
    lines += ["", "## Stage times", "", "| stage | wall s |", "|---|---:|"]
    lines += [f"| {name} | {out['wall_s']:.0f} |" for name, out in done.items()]
    return "\n".join(lines) + "\n"


def _seed_level_markdown(level: dict[str, Any]) -> list[str]:
    lines = ["", "## Seed-level comparisons (paired by seed, stratified bootstrap over densities)", ""]
    if "note" in level:
        return [*lines, level["note"] + "."]
    lines += [f"{level['seeds']} paired seeds. Effect = relative change of the first variant against the "
              "second; the verdict is \"tie\" whenever the 95 % interval of the difference holds 0.", "",
              "| endpoint | effect [95 % CI] | difference [95 % CI] | verdict |", "|---|---|---|---|"]
    for name, e in level["comparisons"].items():
        lo, hi = e["ci95"]
        dlo, dhi = e["difference_ci95"]
        effect = f"{e['estimate']:+.1%} [{lo:+.1%}, {hi:+.1%}]" if math.isfinite(e["estimate"]) \
            else "n/a (zero baseline)"
        difference = f"{e['difference']:+.4f} [{dlo:+.4f}, {dhi:+.4f}]"
        lines.append(f"| {name} | {effect} | {difference} | {e['words']} |")
    p = level["power"]
    if p and p["seeds_for_80_percent"]:
        lines += ["", f"Power: to detect a {p['relative_reduction']:.0%} lower collision rate than "
                  f"handcrafted's {p['baseline']:.3f} with the measured seed-to-seed spread of the paired "
                  f"difference ({p['paired_sd']:.4f}), these {level['seeds']} seeds give "
                  f"{p['power_with_these_seeds']:.0%} power; 80 % needs {p['seeds_for_80_percent']} seeds."]
    return lines
