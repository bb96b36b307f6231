"""Reading the JSON files safelane writes (configs, checkpoints, manifests, stage records) safely.

Every such file is read through :func:`read_json_file` (bounded size, UTF-8, valid JSON) and, where
it has a typed form, validated with :func:`parse_record` against that dataclass (pydantic in strict
mode: no type coercion, nested dataclasses checked and built, their ``__post_init__`` checks run;
unknown keys are refused). Any problem becomes one :class:`~safelane.core.errors.SafelaneError` line
naming the file and the field, never a traceback.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any, TypeVar

from safelane.core.errors import SafelaneError
from safelane.core.fileio import read_bounded

T = TypeVar("T")

MAX_JSON_BYTES = 64 << 20
"""Largest JSON file read (a bigger one is refused before it is read)."""
INT64_RANGE = (-(2**63), 2**63)
"""Integers a record may hold (``low <= n < high``), as on the command line: a bigger one is refused."""


class DuplicateKeyError(ValueError):
    """A JSON object names a key twice (Python's json keeps the last silently)."""


def _unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise DuplicateKeyError(f"duplicate key {key!r}")
        out[key] = value
    return out


def loads_json(text: str | bytes, **kwargs: Any) -> Any:
    """``json.loads`` that refuses an object naming a key twice (:class:`DuplicateKeyError`).

    >>> loads_json('{"a": 1, "a": 2}')
    Traceback (most recent call last):
    ...
    safelane.core.records.DuplicateKeyError: duplicate key 'a'
    """
    return json.loads(text, object_pairs_hook=_unique_pairs, **kwargs)


def value_problem(value: Any, finite: bool = False, max_values: int | None = None) -> str | None:
    """What the command line would refuse in parsed data (``place: problem``), else None.

    Every integer must fit in 64 bits; with ``finite``, every float must be finite; with
    ``max_values``, the data may hold at most that many values, each alias of a YAML file counted
    every time it is used (so the walk itself stays bounded).

    >>> value_problem({"a": [1, 2**70]})
    'a.1: must fit in 64 bits, got 1180591620717411303424'
    """
    budget = [max_values] if max_values is not None else None
    problem = _walk(value, finite, budget, "")
    if problem is None and budget is not None and budget[0] < 0:
        return f"expands to more than {max_values:,} values (nested YAML aliases?)"
    return problem


def _walk(value: Any, finite: bool, budget: list[int] | None, where: str) -> str | None:
    if budget is not None:
        budget[0] -= 1
        if budget[0] < 0:
            return None         # value_problem says so
    name = where or "(top level)"
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return None
    if isinstance(value, int):
        fits = INT64_RANGE[0] <= value < INT64_RANGE[1]
        return None if fits else f"{name}: must fit in 64 bits, got {value}"
    if isinstance(value, float):
        return None if not finite or math.isfinite(value) else f"{name}: must be a finite number, got {value}"
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, item in items:
        if budget is not None and budget[0] < 0:
            return None
        found = _walk(item, finite, budget, f"{where}.{key}" if where else str(key))
        if found:
            return found
    return None


def read_json_file(path: str | Path, error: type[SafelaneError] = SafelaneError,
                   what: str = "file") -> Any:
    """The parsed JSON of ``path``; ``error`` with one line if it is missing, too big or not JSON."""
    path = Path(path)
    try:
        raw = read_bounded(path, MAX_JSON_BYTES)
        if raw is None:
            raise error(f"{path} is larger than {MAX_JSON_BYTES >> 20} MiB; not a safelane {what}")
        text = raw.decode("utf-8")
        return loads_json(text)
    except FileNotFoundError:
        raise error(f"{path} does not exist") from None
    except IsADirectoryError:
        raise error(f"{path} is a directory, not a {what}") from None
    except DuplicateKeyError as exc:
        raise error(f"{path} is not a safelane {what}: {exc} (edited by hand?)") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise error(f"{path} is not valid JSON ({type(exc).__name__}: truncated, binary or edited)"
                    ) from None
    except OSError as exc:
        raise error(f"cannot read {path}: {exc.strerror or exc}") from None


def parse_record(cls: type[T], data: Any, where: str, error: type[SafelaneError] = SafelaneError,
                 shown_path: Callable[[tuple], str] | None = None) -> T:
    """``data`` (parsed JSON) as an instance of the dataclass ``cls``, validated strictly.

    Args:
        cls: the dataclass.
        data: its parsed JSON.
        where: what ``data`` came from (starts the error message).
        error: the exception raised for a problem.
        shown_path: how a field path is named in the message (default: dotted).
    """
    from pydantic import ValidationError

    unknown = _unknown_keys(cls, data)
    if unknown:
        raise error(f"{where}: unknown field {unknown[0]!r}")
    problem = value_problem(data)
    if problem:
        raise error(f"{where}: {problem}")
    try:
        return _adapter(cls).validate_json(json.dumps(data, allow_nan=True), strict=True)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = (shown_path or _dotted)(tuple(first["loc"]))
        msg = str(first["msg"]).removeprefix("Value error, ")
        if loc and _names_a_field(cls, tuple(first["loc"]), msg):  # "ddqn" + "lr must be ..."
            raise error(f"{where}: {loc}.{msg}") from None
        raise error(f"{where}: {loc}: {msg}" if loc else f"{where}: {msg}") from None


def _names_a_field(cls: Any, path: tuple, msg: str) -> bool:
    """Whether ``msg`` starts with a field of the dataclass at record path ``path`` (``lr must …``)."""
    import dataclasses
    import typing

    for part in path:
        if not dataclasses.is_dataclass(cls) or not isinstance(part, str):
            return False
        cls = typing.get_type_hints(cls).get(part)
    word = msg.split(" ", 1)[0]
    return dataclasses.is_dataclass(cls) and word in {f.name for f in dataclasses.fields(cls)}


def _dotted(path: tuple) -> str:
    return ".".join(str(p) for p in path) or "(top level)"


def require_type(value: Any, kind: type | tuple[type, ...], where: str,
                 error: type[SafelaneError] = SafelaneError) -> Any:
    """``value`` if it is a ``kind`` (bools are not numbers here), else ``error``."""
    if not isinstance(value, kind) or (isinstance(value, bool) and bool not in _as_tuple(kind)):
        names = "/".join(k.__name__ for k in _as_tuple(kind))
        raise error(f"{where} must be {names}, got {type(value).__name__}")
    return value


def _as_tuple(kind: type | tuple[type, ...]) -> tuple[type, ...]:
    return kind if isinstance(kind, tuple) else (kind,)


@cache
def _adapter(cls: type):
    from pydantic import TypeAdapter

    return TypeAdapter(cls)


def _unknown_keys(cls: Any, data: Any, prefix: str = "") -> list[str]:
    """Dotted keys of ``data`` that no field of the (nested) dataclass ``cls`` declares."""
    if not (dataclasses.is_dataclass(cls) and isinstance(data, dict)):
        return []
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    out = [f"{prefix}{k}" for k in data if k not in names]
    for name in names:
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            out += _unknown_keys(kind, data.get(name), f"{prefix}{name}.")
        elif typing.get_origin(kind) is list and typing.get_args(kind) and \
                dataclasses.is_dataclass(typing.get_args(kind)[0]) and isinstance(data.get(name), list):
            for i, item in enumerate(data[name]):
                out += _unknown_keys(typing.get_args(kind)[0], item, f"{prefix}{name}.{i}.")
    return out
