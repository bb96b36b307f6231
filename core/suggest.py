""""Did you mean …?": the closest of the names a user could have meant (difflib's ratio)."""

from __future__ import annotations

import difflib
from collections.abc import Iterable

CUTOFF = 0.6
"""Least similarity (difflib's ratio, 0..1) for a name to be suggested."""


def closest(word: str, names: Iterable[str], cutoff: float = CUTOFF) -> str | None:
    """The name most like ``word`` (underscores read as dashes), or None when none is close.

    >>> closest("trian-agent", ["train-agent", "evaluate"])
    'train-agent'
    >>> closest("zzz", ["train-agent"]) is None
    True
    """
    names = list(names)
    found = difflib.get_close_matches(word.replace("_", "-"), [n.replace("_", "-") for n in names], 1, cutoff)
    if not found:
        return None
    return next(n for n in names if n.replace("_", "-") == found[0])


def did_you_mean(word: str, names: Iterable[str]) -> str:
    """``"; did you mean X?"`` for the closest name, or ``""``.

    >>> did_you_mean("--episods", ["--episodes", "--seed"])
    '; did you mean --episodes?'
    """
    found = closest(word, names)
    return f"; did you mean {found}?" if found else ""
