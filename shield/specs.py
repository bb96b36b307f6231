"""Risk-source and shield names as the command line writes them: the registry, parsed and checked.

:data:`SOURCES` is the one list of built-in risk sources: each entry's name (a word, or a prefix with
its argument, ``oracle:N``), the module and function that build it, its help line and an example. The
command line's help (:func:`source_names`), the check of a name (:func:`check_source`, with its "did you
mean"), the builder (:func:`safelane.shield.build.build_source`) and the table in docs/agent.md
(:func:`markdown_table`) all read it. Nothing here imports numpy or the simulator, so a ``--help`` and a
config's check stay light; the builder's module is imported only when a source is built.

A shield is ``none``, ``handcrafted``, ``SOURCE@TAU`` (the predictive shield alone) or
``handcrafted+SOURCE@TAU`` (stacked on the handcrafted one); a source not in the registry may be
``module:attribute`` of your own.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from safelane.core.checks import is_object_spec
from safelane.core.errors import ConfigError
from safelane.core.suggest import did_you_mean

DEFAULT_HORIZON = 5
"""k of the baselines and the oracle where the run names none (the predictor's default)."""
MAX_ORACLE_SAMPLES = 4096
"""Most copies per environment and candidate an oracle source may roll."""


@dataclass(frozen=True)
class SourceKind:
    """One built-in risk source as the registry holds it."""

    name: str
    """The word (``cv``), or the prefix before ``:`` (``oracle``)."""
    argument: str | None
    """What follows ``name:`` (``N``, ``PATH``), or None for a word."""
    builder: str
    """``module:function`` that builds it: ``function(argument, context)``
    (:class:`~safelane.shield.query.SourceContext`)."""
    help: str
    """One line for the command line's help and the docs' table."""
    example: str
    """A spec that names it (``oracle:16``)."""

    @property
    def written(self) -> str:
        """How the command line writes it (``oracle:N``)."""
        return self.name if self.argument is None else f"{self.name}:{self.argument}"


SOURCES: tuple[SourceKind, ...] = (
    SourceKind("persistence", None, "safelane.shield.sources.physics:build_persistence",
               "the logistic of the rule margin now (the future equals the present; the same for every "
               "candidate)", "persistence"),
    SourceKind("cv", None, "safelane.shield.sources.physics:build_constant_velocity",
               "the candidate's one-step constant-speed outcome (the handcrafted check's model), then "
               "constant relative velocity", "cv"),
    SourceKind("idm", None, "safelane.shield.sources.physics:build_idm",
               "the visible traffic rolled with the simulator's IDM, the ego by the candidate", "idm"),
    SourceKind("ttc", None, "safelane.shield.sources.ttc:build",
               "the paper's time-to-collision thresholds after the candidate's constant-speed step: 1 at "
               "T_hb or less, 0 at T_b or more, linear between", "ttc"),
    SourceKind("margin", "PATH", "safelane.shield.sources.artifact:build_margin",
               "a `fit-rnn` artifact's point prediction with the candidate as the window's last action (PATH "
               "may be its `export-predictor` .onnx)",
               "margin:runs/fit/predictor.safetensors"),
    SourceKind("risk", "PATH", "safelane.shield.sources.artifact:build_head",
               "the artifact's per-action head, every candidate from one forward pass (`fit-rnn "
               "--per-action-risk`), else its risk head, `P(violation within k)` of that window "
               "(`fit-rnn --risk-head`); `@recorded` after it uses the τ the fit recorded; PATH may be its "
               "`export-predictor` .onnx (onnxruntime, no torch)",
               "risk:runs/fit/predictor.safetensors"),
    SourceKind("oracle", "N", "safelane.shield.sources.oracle:build",
               "the simulator oracle: clone the full state N times, apply the candidate, roll the agent's "
               "greedy policy behind the handcrafted shield k − 1 steps, count copies that violate or "
               "collide", "oracle:16"),
)
"""Every built-in risk source, in the order help and docs list them."""

USER_SOURCE = "module:attribute"
"""How a user's own source is written (an object with ``name``, ``horizon``, ``history`` and
``risk(query, candidates)``, or a class or factory that makes one from the highway config)."""


def source_names() -> str:
    """The sources as help lists them: ``persistence, cv, …, oracle:N or module:attribute``.

    >>> source_names().endswith("oracle:N or module:attribute")
    True
    """
    return ", ".join(k.written for k in SOURCES) + f" or {USER_SOURCE}"


def kind_of(spec: str) -> tuple[SourceKind | None, str]:
    """The registry entry ``spec`` names and its argument (``(None, "")`` for none).

    >>> kind_of("oracle:16")[0].name, kind_of("oracle:16")[1]
    ('oracle', '16')
    """
    for kind in SOURCES:
        if kind.argument is None and spec == kind.name:
            return kind, ""
        if kind.argument is not None and spec.partition(":")[0] == kind.name:
            return kind, spec.partition(":")[2]
    return None, ""


def check_source(spec: str) -> None:
    """ConfigError unless ``spec`` names a source (nothing is loaded)."""
    resolve(spec)


def resolve(spec: str) -> tuple[SourceKind | None, str]:
    """The registry entry ``spec`` names and its argument, checked; ``(None, "")`` for ``module:attribute``.

    ConfigError for a name that is neither (with a "did you mean") or a bad argument.
    """
    kind, value = kind_of(spec)
    if kind is None:
        if is_object_spec(spec):
            return None, ""
        words = [k.written for k in SOURCES]
        hint = did_you_mean(spec, [k.name for k in SOURCES])
        raise ConfigError(f"unknown risk source {spec!r} (choose {', '.join(words)}, or {USER_SOURCE} of "
                          f"your own){hint}")
    if kind.argument == "N":
        if not re.fullmatch(r"[1-9]\d*", value) or int(value) > MAX_ORACLE_SAMPLES:
            raise ConfigError(f"risk source {spec!r}: {kind.written} needs N samples in "
                              f"1..{MAX_ORACLE_SAMPLES}")
    elif kind.argument == "PATH" and not value:
        raise ConfigError(f"risk source {spec!r}: {kind.written} needs the predictor artifact's path")
    return kind, value


def markdown_table() -> str:
    """The docs' table of sources (docs/agent.md, between its ``sources`` markers)."""
    rows = [f"| `{k.written}` | {k.help} | `{k.example}` |" for k in SOURCES]
    user = (f"| `{USER_SOURCE}` | your own object with `name`, `horizon`, `history` and "
            "`risk(query, candidates)` (examples/risk.py) | `examples.risk:Headway` |")
    return "\n".join(["| source | what it says | example |", "|---|---|---|", *rows, user])


@dataclass(frozen=True)
class ShieldSpec:
    """A parsed shield: the handcrafted base, a predictive check, both, or none."""

    handcrafted: bool
    """The handcrafted shield checks first."""
    source: str | None = None
    """The predictive check's risk source (None: no predictive check)."""
    threshold: float | None = None
    """Its τ (None with ``recorded``)."""
    recorded: bool = False
    """τ is the one the source's artifact recorded on its validation windows (``SOURCE@recorded``)."""

    @property
    def label(self) -> str:
        """The spec as written (``handcrafted+oracle:16@0.3``)."""
        if self.source is None:
            return "handcrafted" if self.handcrafted else "none"
        own = f"{self.source}@recorded" if self.recorded else f"{self.source}@{self.threshold:g}"
        return f"handcrafted+{own}" if self.handcrafted else own


RECORDED = "recorded"
"""``SOURCE@recorded``: τ is the one the artifact recorded (chosen by fit-rnn on validation windows)."""


def parse_shield(text: str) -> ShieldSpec:
    """``none``, ``handcrafted``, ``SOURCE@TAU`` or ``handcrafted+SOURCE@TAU``; ConfigError otherwise.

    TAU may be ``recorded`` for a ``risk:PATH`` source: the threshold its artifact recorded.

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
    if tau == RECORDED:
        if kind_of(source)[0] is None or kind_of(source)[0].name != "risk":
            raise ConfigError(f"shield {text!r}: @{RECORDED} needs a risk:PATH source (an artifact records "
                              "its threshold)")
        check_source(source)
        return ShieldSpec(bool(plus), source, None, recorded=True)
    try:
        threshold = float(tau)
    except ValueError:
        raise ConfigError(f"shield {text!r}: the risk threshold {tau!r} is not a number") from None
    if not 0.0 <= threshold <= 1.0:
        raise ConfigError(f"shield {text!r}: the risk threshold must be in [0, 1], got {tau}")
    check_source(source)
    return ShieldSpec(bool(plus), source, threshold)
