"""Episode predicates of ``datasets filter --where``: a small language over the episode index.

An expression is clauses joined by ``and``; each clause is one of::

    collision                 a boolean column is true      (also: not collision)
    return > 50               a comparison: == != < <= > >=
    n_traffic in 10..20       an inclusive range
    seed in 100..199

The columns are those of the episode index (:data:`safelane.datasets.episodes.INDEX_FIELDS`). The
expression is parsed, never evaluated as code.

>>> import pyarrow as pa
>>> index = pa.table({"collision": [True, False, False], "return": [1.0, 60.0, 70.0],
...                   "n_traffic": pa.array([5, 12, 30], pa.int16())})
>>> episode_mask(index, "not collision and n_traffic in 10..20").tolist()
[False, True, False]
"""

from __future__ import annotations

import operator
import re
from typing import TYPE_CHECKING

import numpy as np

from safelane.core.errors import ConfigError

from .episodes import INDEX_FIELDS

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pyarrow as pa

FIELDS = tuple(name for name, _, _ in INDEX_FIELDS if name != "row_start")
"""Columns an expression may name."""
_NUMBER = r"-?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
# ASCII only: Python's \d and float() read other scripts' digits (an Arabic-Indic 1 would count as 1,
# while U+2212 MINUS is refused); an expression is written in the digits the index prints.
_COMPARE = re.compile(rf"(\w+)\s*(==|!=|<=|>=|<|>)\s*({_NUMBER}|true|false)", re.ASCII)
_RANGE = re.compile(rf"(\w+)\s+in\s+({_NUMBER})\s*\.\.\s*({_NUMBER})", re.ASCII)
_FLAG = re.compile(r"(not\s+)?(\w+)", re.ASCII)
_OPS = {"==": operator.eq, "!=": operator.ne, "<": operator.lt, "<=": operator.le, ">": operator.gt,
        ">=": operator.ge}


def episode_mask(index: pa.Table, expression: str) -> np.ndarray:
    """Which episodes (rows of ``index``) ``expression`` keeps; ConfigError naming what is wrong."""
    clauses = [c.strip() for c in re.split(r"\s+and\s+", expression.strip())]
    if not expression.strip() or any(not c for c in clauses):
        raise ConfigError(f"where: empty expression or clause in {expression!r}")
    mask = np.ones(index.num_rows, dtype=bool)
    for clause in clauses:
        mask &= _clause(index, clause)
    return mask


def _clause(index: pa.Table, clause: str) -> np.ndarray:
    if m := _RANGE.fullmatch(clause):
        values = _column(index, m.group(1), numeric=True)
        return (values >= float(m.group(2))) & (values <= float(m.group(3)))
    if m := _COMPARE.fullmatch(clause):
        name, op, text = m.groups()
        boolean = text in ("true", "false")
        values = _column(index, name, numeric=not boolean)
        if boolean and values.dtype != bool:
            raise ConfigError(f"where: {name} is a number; compare it with a number, not {text}")
        return _OPS[op](values, text == "true" if boolean else float(text))
    if m := _FLAG.fullmatch(clause):
        values = _column(index, m.group(2), numeric=False)
        if values.dtype != bool:
            raise ConfigError(f"where: {m.group(2)} is a number; compare it (e.g. {m.group(2)} > 0)")
        return ~values if m.group(1) else values
    raise ConfigError(f"where: cannot read {clause!r}; write e.g. 'collision', 'not collision', "
                      "'return > 50' or 'n_traffic in 10..20', joined by 'and'")


def _column(index: pa.Table, name: str, numeric: bool) -> np.ndarray:
    if name not in FIELDS:
        raise ConfigError(f"where: unknown column {name!r}; the episode index has {', '.join(FIELDS)}")
    values = index.column(name).to_numpy(zero_copy_only=False)
    if numeric and values.dtype == bool:
        raise ConfigError(f"where: {name} is true or false; write '{name}' or 'not {name}'")
    return values
