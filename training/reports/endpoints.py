"""The endpoints of ``reproduce``, fixed before any run (see docs/reproduce.md), and their verdicts.

Every comparison is paired by seed and decided by the paired t-interval of the per-seed differences
(:func:`safelane.training.reports.seed_stats.paired_effect`); the verdict words come from that interval only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from safelane.training.reports.seed_stats import (
    episodes_to_threshold,
    holm,
    normalized_auc,
    paired_effect,
    paired_sd,
    pooled,
    power,
    recompute,
    seeds_for_power,
)
from safelane.training.runtime.records import EvaluationRow

VARIANTS = ("none", "handcrafted", "both")
"""The paper's three variants, in its order."""
PAIRS = (("both", "handcrafted"), ("handcrafted", "none"))
"""The comparisons: does the learned module help on top of the rule; does the rule help."""
RETURN_THRESHOLD = -100.0
"""Block-mean training return whose first crossing is the episodes-to-threshold endpoint."""
AUC_LOW, AUC_HIGH = -200.0, 0.0
"""Fixed returns the learning-curve area is normalized by (about untrained, best possible)."""
DETECT_REDUCTION = 0.2
"""The relative reduction of the collision rate the power is computed for (pre-specified, with the
endpoints, before any run; not the observed effect)."""
PRIMARY_FAMILY = "primary: the collision rate of both comparisons (Holm-adjusted, family-wise 5 %)"
"""What the Holm-adjusted verdicts cover; every other comparison is exploratory (unadjusted)."""
EXPLORATORY = "exploratory: unadjusted for the number of comparisons"
"""The family of the secondary comparisons."""


@dataclass(frozen=True)
class Endpoint:
    """One measured quantity and how its verdicts are worded."""

    name: str
    """Key in claims.json."""
    label: str
    """How the report names it."""
    lower: str
    """Verdict word when a's interval of a - b is below 0."""
    higher: str
    """Verdict word when it is above 0."""


COLLISIONS = Endpoint("collision_rate", "collision rate (evaluation, pooled over densities)", "fewer", "more")
AT_DENSITY = Endpoint("collision_rate", "collision rate (evaluation) at one density", "fewer", "more")
SECONDARY = (
    Endpoint("learning_auc", "normalized area under the training-return curve", "slower", "faster"),
    Endpoint("episodes_to_threshold", f"episodes to a block-mean training return of {RETURN_THRESHOLD:.0f}",
             "faster", "slower"),
    Endpoint("final_return", "final training return (last block)", "lower", "higher"),
    Endpoint("eval_return", "evaluation return (pooled over densities)", "lower", "higher"),
    Endpoint("eval_speed_mps", "evaluation speed [m/s] (pooled over densities)", "slower", "faster"),
)
"""The secondary endpoints, besides the collision rate at each density."""


def seed_tables(rows: list[EvaluationRow], curves: dict[str, list[dict]], episodes: int, block: int
                ) -> tuple[list[int], list[int], dict[str, dict[str, np.ndarray]]]:
    """Per variant and endpoint, the ``(seeds, strata)`` values the comparisons resample.

    Evaluation endpoints have one stratum per density; learning-curve endpoints one stratum. A seed
    that never reaches :data:`RETURN_THRESHOLD` counts ``episodes + block`` episodes.

    Returns:
        The seeds, the densities and the tables (every variant must have the same seeds).
    """
    seeds = sorted({_seed(r) for r in rows})
    densities = sorted({int(r.traffic) for r in rows})
    tables: dict[str, dict[str, np.ndarray]] = {}
    for v in VARIANTS:
        by = {(_seed(r), int(r.traffic)): r for r in rows if r.policy.split("/")[0] == v}
        missing = [(s, d) for s in seeds for d in densities if (s, d) not in by]
        if missing:
            raise ValueError(f"{v} has no evaluation of seed {missing[0][0]} at {missing[0][1]} vehicles")

        def grid(field: str, by: dict = by) -> np.ndarray:
            return np.array([[float(getattr(by[(s, d)], field)) for d in densities] for s in seeds])

        per_block = curve_grid(curves[v], seeds)
        ends = np.array(sorted({r["episode"] for r in curves[v]}), dtype=np.float64)
        first = episodes_to_threshold(per_block, ends, RETURN_THRESHOLD)
        first[~np.isfinite(first)] = episodes + block
        tables[v] = {"collision_rate": grid("collisions") / grid("episodes"),
                     "eval_return": grid("mean_return"), "eval_speed_mps": grid("mean_speed_mps"),
                     "learning_auc": normalized_auc(per_block, AUC_LOW, AUC_HIGH)[:, None],
                     "episodes_to_threshold": first[:, None], "final_return": per_block[:, -1:]}
    return seeds, densities, tables


def endpoint_claims(seeds: list[int], densities: list[int], tables: dict[str, dict[str, np.ndarray]]
                    ) -> dict[str, Any]:
    """The primary and secondary comparisons, with the power of the primary one.

    Args:
        seeds: the paired seeds.
        densities: the evaluation strata (traffic vehicles).
        tables: the per-seed values, from :func:`seed_tables`.

    Returns:
        ``seeds``, ``primary`` and ``secondary`` (lists of comparisons: endpoint, a, b, stratum, the
        :class:`~safelane.training.reports.seed_stats.Effect` fields and ``words``) and ``power``; with fewer
        than two seeds only ``seeds`` and a ``note``.
    """
    out: dict[str, Any] = {"seeds": seeds, "primary": [], "secondary": [], "power": None}
    if len(seeds) < 2:
        out["note"] = (f"{len(seeds)} seed: a seed-level interval needs at least 2 seeds, so this run has no "
                       "verdict, and any difference in its tables is within the noise between seeds")
        return out
    for a, b in PAIRS:
        out["primary"].append(_compare(COLLISIONS, tables, a, b, "pooled over densities"))
    adjusted = holm([recompute(c) for c in out["primary"]])
    for c, word in zip(out["primary"], adjusted, strict=True):
        c.update(family=PRIMARY_FAMILY, holm_verdict=word, holm_words=_word(COLLISIONS, word))
    for k, d in enumerate(densities):
        out["secondary"].append(_compare(AT_DENSITY, tables, "both", "handcrafted", f"{d} vehicles", k))
    for endpoint in SECONDARY:
        for a, b in PAIRS:
            out["secondary"].append(_compare(endpoint, tables, a, b, "pooled"))
    out["power"] = _power(tables["both"]["collision_rate"], tables["handcrafted"]["collision_rate"])
    return out


def _compare(endpoint: Endpoint, tables: dict, a: str, b: str, stratum: str, column: int | None = None
             ) -> dict[str, Any]:
    va, vb = tables[a][endpoint.name], tables[b][endpoint.name]
    if column is not None:
        va, vb = va[:, column:column + 1], vb[:, column:column + 1]
    e = paired_effect(va, vb)
    return {"endpoint": endpoint.name, "label": endpoint.label, "a": a, "b": b, "stratum": stratum,
            "a_value": float(pooled(va)), "b_value": float(pooled(vb)), **asdict(e),
            "words": _word(endpoint, e.verdict), "family": EXPLORATORY,
            "provenance": "pre-specified (docs/reproduce.md, fixed before any run)"}


def _word(endpoint: Endpoint, verdict: str) -> str:
    return {"lower": endpoint.lower, "higher": endpoint.higher}.get(verdict, verdict)


def _power(both: np.ndarray, handcrafted: np.ndarray) -> dict[str, Any]:
    sd, base = paired_sd(both, handcrafted), float(pooled(handcrafted))
    target = DETECT_REDUCTION * base
    able = sd > 0 and target > 0
    n = both.shape[0]
    return {"endpoint": "collision_rate: both vs handcrafted", "baseline": base,
            "relative_reduction": DETECT_REDUCTION, "paired_sd": sd,
            "observed_mean_difference": float(pooled(both) - base),
            "power_with_these_seeds": power(n, target, sd) if able else None,
            "seeds_for_80_percent": seeds_for_power(target, sd) if able else None}


def _seed(row: EvaluationRow) -> int:
    return int(row.policy.split("seed")[-1])


def curve_grid(curve: list[dict], seeds: list[int]) -> np.ndarray:
    """``(seeds, blocks)`` block-mean returns of one variant on its block grid."""
    ends = sorted({r["episode"] for r in curve})
    table = {(r["seed"], r["episode"]): r["mean_return"] for r in curve}
    missing = [(s, e) for s in seeds for e in ends if (s, e) not in table]
    if missing:
        raise ValueError(f"the learning curve lacks seed {missing[0][0]} at episode {missing[0][1]}")
    return np.array([[table[(s, e)] for e in ends] for s in seeds])
