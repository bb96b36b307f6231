"""Violation probabilities in an accuracy report: the risk head's, and the oracle's (the limit).

A predictor fitted with a risk head outputs ``P(violation at step j)`` and ``P(violation within k)``;
they are scored as probabilities (:func:`probability_section`) beside the margin-scored rows.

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


def probability_section(p_step: np.ndarray, p_within: np.ndarray, violations: np.ndarray) -> dict[str, Any]:
    """Probabilities of violation at each step ``(n, k)`` and within k ``(n,)`` against the truth.

    ``within_k`` holds AUPRC, Brier, log-loss, ECE and reliability bins; ``at_step_auprc`` one AUPRC
    per step.
    """
    return {"within_k": probability_scores(violations.any(axis=1), p_within),
            "at_step_auprc": [probability_scores(violations[:, j], p_step[:, j])["auprc"]
                              for j in range(violations.shape[1])]}


def risk_section(risk: np.ndarray, violations: np.ndarray) -> dict[str, Any]:
    """The risk head's ``(n, k + 1)`` probabilities scored (see :func:`probability_section`)."""
    return probability_section(risk[:, :-1], risk[:, -1], violations)


def oracle_section(oracle: OracleWindows, violations: np.ndarray, mask: np.ndarray, targets: np.ndarray,
                   methods: dict[str, dict], risk: dict[str, Any] | None = None) -> dict[str, Any]:
    """Scores of the oracle's probabilities and each method's share of the persistence→oracle gap.

    Args:
        oracle: the oracle columns of the windows.
        violations: ``(n, k)`` true rule violations at each future step.
        mask: ``(n, k, 20)`` comparable features (as for the other methods' displacement).
        targets: ``(n, k, 20)`` true future states.
        methods: the report's scored methods (their ``rule.within_k.auprc`` is placed on the gap).
        risk: the risk head's section, if the predictor has one (placed on the gap as ``model_risk``).
    """
    section = probability_section(oracle.p_step, oracle.p_within, violations)
    limit = section["within_k"]["auprc"]
    base = methods["persistence"]["rule"]["within_k"]["auprc"]
    scores = {name: m["rule"]["within_k"]["auprc"] for name, m in methods.items()}
    if risk is not None:
        scores["model_risk"] = risk["within_k"]["auprc"]
    return {"samples": int(oracle.samples), **section,
            "mean_future_displacement": displacement(oracle.mean_future, targets, mask),
            "gap_closed_within_k": {name: gap_share(a, base, limit) for name, a in scores.items()}}


def gap_share(auprc: float, persistence: float, oracle: float) -> float:
    """``(auprc - persistence) / (oracle - persistence)``; NaN when the oracle is no better.

    >>> gap_share(0.6, 0.4, 0.9)
    0.4
    """
    gap = oracle - persistence
    if not (math.isfinite(gap) and gap > 0 and math.isfinite(auprc)):
        return float("nan")
    return round((auprc - persistence) / gap, 12)


def risk_markdown(section: dict[str, Any], fmt) -> list[str]:
    """The risk head's probabilities: AUPRC within k and per step, Brier, log-loss, ECE."""
    w = section["within_k"]
    return ["## The risk head: violation probabilities", "",
            "| score | AUPRC within k | recall at precision 0.8 | Brier | log-loss | ECE | AUPRC per step |",
            "|---|---|---|---|---|---|---|",
            f"| model_risk | {fmt(w['auprc'])} | {fmt(w['recall_at_p80'])} | {fmt(w['brier'], 4)} | "
            f"{fmt(w['log_loss'], 4)} | "
            f"{fmt(w['ece'], 4)} | {' / '.join(fmt(a) for a in section['at_step_auprc'])} |", ""]


def oracle_markdown(section: dict[str, Any], fmt) -> list[str]:
    """The report's "limit" section: the oracle's scores and every method's share of the gap."""
    w = section["within_k"]
    lines = ["## The limit: the simulator oracle", "",
             f"`P(violation within k)` from {section['samples']} simulator copies of the full state per "
             "window (the executed action first, the behaviour policy after): no predictor of the "
             "indicators can do better, up to the oracle's Monte-Carlo error.", "",
             "| oracle | AUPRC | recall at precision 0.8 | Brier | log-loss | ECE | ADE of its mean future "
             "[m] |",
             "|---|---|---|---|---|---|---|",
             f"| within k | {fmt(w['auprc'])} | {fmt(w['recall_at_p80'])} | {fmt(w['brier'], 4)} | "
             f"{fmt(w['log_loss'], 4)} | "
             f"{fmt(w['ece'], 4)} | {fmt(section['mean_future_displacement']['ade'])} |", "",
             "| method | share of the persistence→oracle AUPRC gap closed |", "|---|---|"]
    lines += [f"| {name} | {fmt(share)} |" for name, share in section["gap_closed_within_k"].items()]
    lines += ["", "The ADE of the oracle's mean future is the limit of a mean predictor, not of the "
              "conditional median an absolute error rewards. With N copies a probability is a multiple "
              "of 1/N, so a rare violation can get 0 and the log-loss charges it in full.", ""]
    return lines
