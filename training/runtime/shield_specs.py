"""Risk-source and shield names as the command line writes them: parsed and checked, nothing loaded.

A source is ``persistence``, ``cv`` (constant velocity), ``idm``, ``risk:PATH`` (a ``fit-rnn``
artifact's risk head), ``margin:PATH`` (its point prediction's rule margin), ``oracle:N`` (the
simulator oracle with N samples) or ``module:attribute`` of your own. A shield is ``none``,
``handcrafted``, ``SOURCE@TAU`` (the predictive shield alone) or ``handcrafted+SOURCE@TAU`` (stacked on
the handcrafted one). Configs check their names here, so a ``--help`` loads no simulator;
:mod:`safelane.training.runtime.risk_sources` builds them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from safelane.core.checks import is_object_spec
from safelane.core.errors import ConfigError

BUILTIN_SOURCES = ("persistence", "cv", "idm")
"""Sources named by a word (the physics baselines)."""
DEFAULT_HORIZON = 5
"""k of the baselines and the oracle where the run names none (the predictor's default)."""
MAX_ORACLE_SAMPLES = 4096
"""Most copies per environment and candidate an oracle source may roll."""


def check_source(spec: str) -> None:
    """ConfigError unless ``spec`` names a source (nothing is loaded)."""
    if spec in BUILTIN_SOURCES:
        return
    prefix, _, value = spec.partition(":")
    if prefix == "oracle":
        if not re.fullmatch(r"[1-9]\d*", value) or int(value) > MAX_ORACLE_SAMPLES:
            raise ConfigError(f"risk source {spec!r}: oracle:N needs N samples in 1..{MAX_ORACLE_SAMPLES}")
        return
    if prefix in ("risk", "margin"):
        if not value:
            raise ConfigError(f"risk source {spec!r}: {prefix}:PATH needs the predictor artifact's path")
        return
    if not is_object_spec(spec):
        raise ConfigError(f"unknown risk source {spec!r} (choose {', '.join(BUILTIN_SOURCES)}, risk:PATH, "
                          "margin:PATH, oracle:N, or module:attribute of your own)")


@dataclass(frozen=True)
class ShieldSpec:
    """A parsed shield: the handcrafted base, a predictive check, both, or none."""

    handcrafted: bool
    """The handcrafted shield checks first."""
    source: str | None = None
    """The predictive check's risk source (None: no predictive check)."""
    threshold: float | None = None
    """Its τ."""

    @property
    def label(self) -> str:
        """The spec as written (``handcrafted+oracle:16@0.3``)."""
        if self.source is None:
            return "handcrafted" if self.handcrafted else "none"
        own = f"{self.source}@{self.threshold:g}"
        return f"handcrafted+{own}" if self.handcrafted else own


def parse_shield(text: str) -> ShieldSpec:
    """``none``, ``handcrafted``, ``SOURCE@TAU`` or ``handcrafted+SOURCE@TAU``; ConfigError otherwise.

    >>> parse_shield("handcrafted+oracle:16@0.3").label
    'handcrafted+oracle:16@0.3'
    """
    if text in ("none", "handcrafted"):
        return ShieldSpec(text == "handcrafted")
    base, plus, rest = text.partition("+")
    if not plus:
        base, rest = "", text
    elif base != "handcrafted":
        raise ConfigError(f"shield {text!r}: only the handcrafted shield stacks (handcrafted+SOURCE@TAU)")
    source, at, tau = rest.rpartition("@")
    if not at or not source:
        raise ConfigError(f"shield {text!r} must be none, handcrafted, SOURCE@TAU or handcrafted+SOURCE@TAU")
    try:
        threshold = float(tau)
    except ValueError:
        raise ConfigError(f"shield {text!r}: the risk threshold {tau!r} is not a number") from None
    if not 0.0 <= threshold <= 1.0:
        raise ConfigError(f"shield {text!r}: the risk threshold must be in [0, 1], got {tau}")
    check_source(source)
    return ShieldSpec(bool(plus), source, threshold)
