"""The safety-speed Pareto front of evaluated policies, with intervals and the goals of issue 15.

The rows of ``evaluate`` (one per policy and density) are grouped by policy family: ``rule``, and each
trained variant (``none/seed0``, ``none/seed1``, ... form ``none``). Per family, per density and pooled
over the densities (the mean of the per-density values), the table gives the collision rate (all and
those the ego was responsible for by RSS), the mean speed and the mean return, each with a 95 %
interval:

- a family of several seeds is a sample of agents: its intervals are over seeds
  (:func:`safelane.training.reports.seed_stats.mean_interval` of each seed's value pooled over the
  densities: a t-interval at every number of seeds);
- a single policy (the scripted rule, or one seed) has only its episodes: Wilson intervals for rates,
  the episode-level intervals of ``evaluate`` for speed and return (pooled: their half-widths combined
  as independent).

A family is on the front when no other family has a lower-or-equal pooled collision rate and a
higher-or-equal pooled speed (return), one of them strictly: point estimates, said as such. The
verdicts against the rule baseline come from intervals only: "fewer collisions" at a density when
the family's interval lies wholly below the rule's, and a return "at least as high" unless its
interval lies wholly below the rule's.
"""

from __future__ import annotations

import csv
import io
import json
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from safelane.core.definitions import COLLISION_CAUSES
from safelane.core.fileio import write_text_atomic
from safelane.rl.agent.evaluation import wilson_interval
from safelane.training.reports.seed_stats import mean_interval
from safelane.training.runtime.records import EvaluationRow

METRICS = ("collision_rate", "responsible_rate", "mean_speed_mps", "mean_return")
"""What every point of the table has, each with an interval."""
MOONSHOT_DENSITIES = (5, 10, 15)
"""Densities of the moonshot goal: zero responsible collisions there."""
MOONSHOT_SPEED_SHARE = 0.9
"""... at no less than this share of the rule's mean speed at every density."""
DOMINANCE_DENSITIES = 3
"""Densities with fewer collisions (intervals apart) a family needs to dominate the rule."""


@dataclass(frozen=True)
class Point:
    """One family at one density (or pooled, ``traffic = "all"``)."""

    family: str
    traffic: str
    seeds: int
    episodes: int
    values: dict[str, float]
    """Point estimate of each of :data:`METRICS`."""
    intervals: dict[str, tuple[float, float]]
    """Its 95 % interval."""


def family_of(policy: str) -> str:
    """``handcrafted/seed3`` -> ``handcrafted``; ``rule`` -> ``rule``; a named shield stays with it.

    >>> family_of("handcrafted/seed3 [handcrafted+oracle:16@0.3]")
    'handcrafted [handcrafted+oracle:16@0.3]'
    """
    name, bracket, shield = policy.partition(" [")
    return name.split("/", 1)[0] + (f" [{shield}" if bracket else "")


def pareto_points(rows: list[EvaluationRow]) -> list[Point]:
    """Every family's points: one per density, then the pooled one."""
    by_family: dict[str, dict[str, dict[int, EvaluationRow]]] = defaultdict(lambda: defaultdict(dict))
    for r in rows:
        by_family[family_of(r.policy)][r.policy][int(r.traffic)] = r
    points = []
    for family, policies in by_family.items():
        densities = sorted(set.intersection(*(set(p) for p in policies.values())))
        grid = [[policies[p][d] for d in densities] for p in sorted(policies)]
        points += _family_points(family, grid, densities)
    return points


def _family_points(family: str, grid: list[list[EvaluationRow]], densities: list[int]) -> list[Point]:
    seeds = len(grid)
    values = {m: np.array([[float(getattr(r, m)) for r in row] for row in grid]) for m in METRICS}
    episodes = np.array([[r.episodes for r in row] for row in grid])
    points = []
    for j, d in enumerate(densities):
        column = [row[j] for row in grid]
        intervals = {m: _interval(values[m][:, [j]], column, m) for m in METRICS}
        points.append(Point(family, str(d), seeds, int(episodes[:, j].sum()),
                            {m: float(values[m][:, j].mean()) for m in METRICS}, intervals))
    pooled = {m: float(values[m].mean()) for m in METRICS}
    intervals = {m: _interval(values[m], [r for row in grid for r in row], m) for m in METRICS}
    points.append(Point(family, "all", seeds, int(episodes.sum()), pooled, intervals))
    return points


def _interval(values: np.ndarray, rows: list[EvaluationRow], metric: str) -> tuple[float, float]:
    """The 95 % interval of the mean of ``values`` ``(seeds, densities)`` (see the module docstring)."""
    if values.shape[0] > 1:  # seeds: each agent's value pooled over the densities
        rate = metric in ("collision_rate", "responsible_rate")
        lo, hi = mean_interval(values.mean(axis=1, keepdims=True), bounds=(0.0, 1.0) if rate else None)
        return (float(lo[0]), float(hi[0]))
    if metric in ("collision_rate", "responsible_rate"):
        count = "collisions" if metric == "collision_rate" else "responsible_collisions"
        # equal episodes per density, so the pooled rate is the rate over all episodes
        return wilson_interval(sum(getattr(r, count) for r in rows), sum(r.episodes for r in rows))
    key = "mean_speed_ci95" if metric == "mean_speed_mps" else "mean_return_ci95"
    half = np.array([(getattr(r, key)[1] - getattr(r, key)[0]) / 2 for r in rows])
    centre = float(np.mean([getattr(r, metric) for r in rows]))
    width = float(np.sqrt((half ** 2).sum()) / len(rows))
    return (centre - width, centre + width)


def front(points: list[Point], objective: str) -> set[str]:
    """Families on the pooled front of (collision rate down, ``objective`` up), by point estimates."""
    pooled = [p for p in points if p.traffic == "all"]
    def dominates(q: Point, p: Point) -> bool:
        (qc, qo), (pc, po) = ((x.values["collision_rate"], x.values[objective]) for x in (q, p))
        return qc <= pc and qo >= po and (qc < pc or qo > po)

    return {p.family for p in pooled if not any(dominates(q, p) for q in pooled if q is not p)}


def goals(points: list[Point], rows: list[EvaluationRow]) -> dict:
    """The issue's two goals, judged from intervals, with what blocks them where they are not met."""
    by = {(p.family, p.traffic): p for p in points}
    families = sorted({p.family for p in points})
    out: dict = {"dominance": {}, "moonshot": {}}
    if "rule" not in families:
        return out
    rule_densities = [p.traffic for p in points if p.family == "rule" and p.traffic != "all"]
    def interval(family: str, traffic: str, metric: str) -> tuple[float, float]:
        return by[(family, traffic)].intervals[metric]

    for family in (f for f in families if f != "rule"):
        fewer = [d for d in rule_densities if (family, d) in by and
                 interval(family, d, "collision_rate")[1] < interval("rule", d, "collision_rate")[0]]
        return_ok = interval(family, "all", "mean_return")[1] >= interval("rule", "all", "mean_return")[0]
        out["dominance"][family] = {
            "fewer_collisions_at": fewer, "return_not_lower": return_ok,
            "met": len(fewer) >= DOMINANCE_DENSITIES and return_ok}
    rule_speed = {int(r.traffic): r.mean_speed_mps for r in rows if r.policy == "rule"}
    for policy in sorted({r.policy for r in rows if r.policy != "rule"}):
        mine = {int(r.traffic): r for r in rows if r.policy == policy}
        responsible = sum(mine[d].responsible_collisions for d in MOONSHOT_DENSITIES if d in mine)
        others = sum(mine[d].collisions - mine[d].responsible_collisions
                     for d in MOONSHOT_DENSITIES if d in mine)
        shares = {d: mine[d].mean_speed_mps / rule_speed[d] for d in mine if d in rule_speed}
        out["moonshot"][policy] = {
            "responsible_at_5_15": responsible, "not_responsible_at_5_15": others,
            "lowest_speed_share": min(shares.values()) if shares else float("nan"),
            "met": responsible == 0 and bool(shares) and min(shares.values()) >= MOONSHOT_SPEED_SHARE
            and all(d in mine for d in MOONSHOT_DENSITIES)}
    return out


def write_pareto(rows: list[EvaluationRow], out_dir: Path) -> dict:
    """``pareto.csv``, ``pareto.md``, ``pareto.json`` and ``pareto.png`` in ``out_dir``; returns the JSON."""
    points = pareto_points(rows)
    fronts = {objective: sorted(front(points, objective)) for objective in ("mean_speed_mps", "mean_return")}
    result = {"points": [asdict(p) for p in points], "front": fronts, "causes": collision_causes(rows),
              "goals": goals(points, rows)}
    write_text_atomic(out_dir / "pareto.csv", _csv(points))
    write_text_atomic(out_dir / "pareto.md", markdown(result))
    write_text_atomic(out_dir / "pareto.json", json.dumps(result, indent=2))
    pareto_figure(points, fronts, out_dir / "pareto.png")
    return result


def _csv(points: list[Point]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["family", "traffic", "seeds", "episodes",
                     *[f"{m}{s}" for m in METRICS for s in ("", "_lo", "_hi")]])
    for p in points:
        writer.writerow([p.family, p.traffic, p.seeds, p.episodes,
                         *[f"{x:.6g}" for m in METRICS for x in (p.values[m], *p.intervals[m])]])
    return buf.getvalue()


def collision_causes(rows: list[EvaluationRow]) -> dict[str, dict[str, int]]:
    """Per policy family, its collisions by cause and how many the ego was responsible for."""
    out: dict[str, dict[str, int]] = {}
    for r in rows:
        counts = out.setdefault(family_of(r.policy), {"responsible": 0, "all": 0})
        counts["all"] += r.collisions
        counts["responsible"] += r.responsible_collisions
        for cause, n in r.collision_causes.items():
            counts[cause] = counts.get(cause, 0) + n
    return out


def markdown(result: dict) -> str:
    """``pareto.md``: the table (pooled first, then per density), the causes and the goals in words."""
    lines = ["# Safety vs speed: the Pareto front", "",
             "Collision rates (all, and those the ego was responsible for by RSS), mean speed and return "
             "with 95 % intervals: over seeds (a t-interval of the per-seed values) for a "
             "family of several seeds, "
             "over episodes for a single policy. `front`: not dominated in (collision rate, speed) / "
             "(collision rate, return) by point estimates.", ""]
    return "\n".join([*lines, *result_lines(result)]) + "\n"


def result_lines(result: dict) -> list[str]:
    """The Markdown of a :func:`write_pareto` result (its JSON form): table, causes, goals."""
    lines = ["| family | traffic | seeds | all collisions | ego responsible | speed m/s | return | front |",
             "|---|---|---:|---|---|---|---|---|"]
    order = sorted(result["points"], key=lambda p: (p["traffic"] != "all",
                                                    int(p["traffic"]) if p["traffic"] != "all" else 0,
                                                    p["family"]))
    for p in order:
        marks = "/".join(name for name, key in (("speed", "mean_speed_mps"), ("return", "mean_return"))
                         if p["traffic"] == "all" and p["family"] in result["front"][key])
        cells = [_cell(p, metric, fmt) for metric, fmt in _FORMATS]
        lines.append(f"| {p['family']} | {p['traffic']} | {p['seeds']} | {' | '.join(cells)} | {marks} |")
    causes = COLLISION_CAUSES[1:]
    lines += ["", "Collisions by cause over every evaluation episode of the family:", "",
              f"| family | {' | '.join(causes)} | ego responsible / all |",
              "|---|" + "---:|" * (len(causes) + 1)]
    for family, c in result["causes"].items():
        lines.append(f"| {family} | {' | '.join(str(c.get(k, 0)) for k in causes)} | "
                     f"{c['responsible']} / {c['all']} |")
    return lines + ["", *goal_lines(result["goals"])]


_FORMATS = (("collision_rate", ".4f"), ("responsible_rate", ".4f"), ("mean_speed_mps", ".2f"),
            ("mean_return", ".1f"))
"""How each of :data:`METRICS` is printed in the tables."""


def _cell(point: dict, metric: str, fmt: str) -> str:
    lo, hi = point["intervals"][metric]
    return f"{point['values'][metric]:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"


def goal_lines(goals_: dict) -> list[str]:
    """The goals of issue 15 in words (empty without the rule baseline)."""
    if not goals_["dominance"]:
        return ["Evaluate with `--policy rule` beside the agents to judge the goals against the rule."]
    lines = ["## Goals", "",
             f"**Dominates the rule** (fewer collisions, intervals apart, at >= {DOMINANCE_DENSITIES} "
             "densities, and a pooled return whose interval is not below the rule's):"]
    for family, g in goals_["dominance"].items():
        where = ", ".join(g["fewer_collisions_at"]) or "no density"
        lines.append(f"- {family}: {'met' if g['met'] else 'not met'} - fewer at {where}; return "
                     f"{'not lower' if g['return_not_lower'] else 'lower (interval below the rule)'}")
    lines += ["", f"**Moonshot** (no responsible collision at {'/'.join(map(str, MOONSHOT_DENSITIES))} "
                  f"vehicles, >= {MOONSHOT_SPEED_SHARE:.0%} of the rule's speed at every density), "
                  "per policy:"]
    for policy, g in goals_["moonshot"].items():
        lines.append(f"- {policy}: {'met' if g['met'] else 'not met'} - {g['responsible_at_5_15']} "
                     f"collisions the ego was responsible for at 5-15 vehicles (and "
                     f"{g['not_responsible_at_5_15']} that were another driver's by RSS); speed at least "
                     f"{g['lowest_speed_share']:.1%} of the rule's at every density")
    return lines


def pareto_figure(points: list[Point], fronts: dict, path: Path) -> None:
    """Pooled collision rate against speed and against return, with intervals; densities faint."""
    from safelane.core.figures import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.2))
    families = sorted({p.family for p in points})
    colors = {f: plt.get_cmap("tab10")(k % 10) for k, f in enumerate(families)}
    for ax, objective, label in ((axes[0], "mean_speed_mps", "mean speed [m/s]"),
                                 (axes[1], "mean_return", "mean return")):
        for f in families:
            mine = [p for p in points if p.family == f]
            pooled = next(p for p in mine if p.traffic == "all")
            dens = [p for p in mine if p.traffic != "all"]
            ax.scatter([p.values["collision_rate"] for p in dens], [p.values[objective] for p in dens],
                       color=colors[f], alpha=0.25, s=12)
            for p in dens:  # each faint point names its density
                ax.annotate(str(p.traffic), (p.values["collision_rate"], p.values[objective]), fontsize=5,
                            color=colors[f], alpha=0.6, xytext=(2, 2), textcoords="offset points")
            x, y = pooled.values["collision_rate"], pooled.values[objective]
            (xlo, xhi), (ylo, yhi) = pooled.intervals["collision_rate"], pooled.intervals[objective]
            # a clipped bound (a rate's t-interval stops at 0) can sit past the estimate: no negative bar
            ax.errorbar([x], [y], xerr=[[max(x - xlo, 0)], [max(xhi - x, 0)]],
                        yerr=[[max(y - ylo, 0)], [max(yhi - y, 0)]], fmt="o",
                        color=colors[f], capsize=3, label=f)
            ax.scatter([pooled.values["responsible_rate"]], [y], facecolors="none", edgecolors=colors[f],
                       s=40)
        on = sorted((p for p in points if p.traffic == "all" and p.family in fronts[objective]),
                    key=lambda p: p.values["collision_rate"])
        ax.step([p.values["collision_rate"] for p in on], [p.values[objective] for p in on], where="post",
                color="0.4", linestyle="--", linewidth=1, label="front (point estimates)")
        ax.set_xlabel("collision rate (filled: all, open: ego responsible)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title("pooled over densities, 95 % intervals", fontsize=10)
    axes[1].scatter([], [], color="0.5", alpha=0.35, s=12, label="one density (its vehicles beside it)")
    axes[1].scatter([], [], facecolors="none", edgecolors="0.3", s=40, label="ego-responsible rate")
    axes[1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
