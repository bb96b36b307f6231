"""The oracle row of an accuracy report: how far every method is from the best possible.

A version collected with ``--oracle-samples N`` carries, for every step, the simulator oracle's
``P(rule violation within k)`` and ``P(violation at step j)`` (Monte-Carlo over N copies of the full
simulator state, the executed action first; :mod:`safelane.rl.agent.oracle`) and its mean future
state. On the same windows as the predictor, those probabilities are scored like a probabilistic
predictor (AUPRC, Brier, log-loss, ECE, reliability bins), and each method's violation-within-k AUPRC
is placed on the way from persistence (share 0) to the oracle (share 1). The oracle's mean future is
scored with the displacement metrics too: it is the limit of a *mean* point predictor; the limit
under an absolute-error metric would be the conditional median, which the columns do not hold.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from .metrics import displacement, probability_scores


class OracleWindows(NamedTuple):
    """The oracle columns at the last history step of each scored window."""

    p_step: np.ndarray
    """``(n, k)`` ``P(violation at step t+j)``."""
    p_within: np.ndarray
    """``(n,)`` ``P(violation at any of t+1..t+k)``."""
    mean_future: np.ndarray
    """``(n, k, 20)`` mean future states."""
    samples: int
    """Copies per estimate (N)."""


def oracle_section(oracle: OracleWindows, violations: np.ndarray, mask: np.ndarray, targets: np.ndarray,
                   methods: dict[str, dict]) -> dict[str, Any]:
    """Scores of the oracle's probabilities and each method's share of the persistence→oracle gap.

    Args:
        oracle: the oracle columns of the windows.
        violations: ``(n, k)`` true rule violations at each future step.
        mask: ``(n, k, 20)`` comparable features (as for the other methods' displacement).
        targets: ``(n, k, 20)`` true future states.
        methods: the report's scored methods (their ``rule.within_k.auprc`` is placed on the gap).
    """
    within = probability_scores(violations.any(axis=1), oracle.p_within)
    at_step = [probability_scores(violations[:, j], oracle.p_step[:, j])["auprc"]
               for j in range(violations.shape[1])]
    base = methods["persistence"]["rule"]["within_k"]["auprc"]
    return {"samples": int(oracle.samples), "within_k": within, "at_step_auprc": at_step,
            "mean_future_displacement": displacement(oracle.mean_future, targets, mask),
            "gap_closed_within_k": {name: gap_share(m["rule"]["within_k"]["auprc"], base, within["auprc"])
                                    for name, m in methods.items()}}


def gap_share(auprc: float, persistence: float, oracle: float) -> float:
    """``(auprc - persistence) / (oracle - persistence)``; NaN when the oracle is no better.

    >>> gap_share(0.6, 0.4, 0.9)
    0.4
    """
    gap = oracle - persistence
    if not (math.isfinite(gap) and gap > 0 and math.isfinite(auprc)):
        return float("nan")
    return round((auprc - persistence) / gap, 12)


def oracle_markdown(section: dict[str, Any], fmt) -> list[str]:
    """The report's "limit" section: the oracle's scores and every method's share of the gap."""
    w = section["within_k"]
    lines = ["## The limit: the simulator oracle", "",
             f"`P(violation within k)` from {section['samples']} simulator copies of the full state per "
             "window (the executed action first, the behaviour policy after): no predictor of the "
             "indicators can do better, up to the oracle's Monte-Carlo error.", "",
             "| oracle | AUPRC | Brier | log-loss | ECE | ADE of its mean future [m] |",
             "|---|---|---|---|---|---|",
             f"| within k | {fmt(w['auprc'])} | {fmt(w['brier'], 4)} | {fmt(w['log_loss'], 4)} | "
             f"{fmt(w['ece'], 4)} | {fmt(section['mean_future_displacement']['ade'])} |", "",
             "| method | share of the persistence→oracle AUPRC gap closed |", "|---|---|"]
    lines += [f"| {name} | {fmt(share)} |" for name, share in section["gap_closed_within_k"].items()]
    lines += ["", "The ADE of the oracle's mean future is the limit of a mean predictor, not of the "
              "conditional median an absolute error rewards. With N copies a probability is a multiple "
              "of 1/N, so a rare violation can get 0 and the log-loss charges it in full.", ""]
    return lines
