"""How a typed config field reads from the command line: argparse keywords, value parsers, help text.

Used by :mod:`.options` to build each command's parser; a field's type decides its parser (module
docstring of :mod:`.options`).
"""

from __future__ import annotations

import argparse
import json
import math
import typing
from collections.abc import Callable
from pathlib import Path
from types import NoneType, UnionType
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.core.options import Shortcut


class _Choices(list):
    """The choices of an optional Literal field: shown with ``none``, which parses to None."""

    def __contains__(self, item: object) -> bool:
        return item is None or list.__contains__(self, item)


def _leaf(kind: Any) -> dict[str, Any]:
    """Argparse keywords of a leaf field type."""
    optional, kind = _strip_optional(kind)
    origin = typing.get_origin(kind)
    if kind is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is Literal:
        choices = typing.get_args(kind)
        shown = _Choices([*choices, *(["none"] if optional else [])])
        return {"type": _nullable(str, optional), "choices": shown}
    if origin is tuple:
        args = typing.get_args(kind)
        item = args[0]
        return {"type": _list_of(_scalar(item)), "nargs": "+", "action": _ExtendFlat,
                "metavar": _metavar(item)}
    if origin is dict or kind is dict:
        return {"type": _nullable(_json_object, optional), "metavar": "JSON"}
    return {"type": _nullable(_scalar(kind), optional), "metavar": _metavar(kind)}


class _ExtendFlat(argparse.Action):
    """Repeated or comma-separated values of a tuple field, in order (``--agent A --agent B``)."""

    def __call__(self, parser, namespace, values, option_string=None):
        items = list(getattr(namespace, self.dest, None) or [])
        for value in values:
            items.extend(value)
        setattr(namespace, self.dest, items)


def _strip_optional(kind: Any) -> tuple[bool, Any]:
    if typing.get_origin(kind) in (typing.Union, UnionType):
        args = [a for a in typing.get_args(kind) if a is not NoneType]
        if len(args) == 1 and len(typing.get_args(kind)) == 2:
            return True, args[0]
    return False, kind


def _scalar(kind: Any) -> Callable[[str], Any]:
    parsers: dict[Any, Callable[[str], Any]] = {int: parse_int, float: parse_float, str: str, Path: str}
    if kind not in parsers:
        raise TypeError(f"no command-line form for fields of type {kind!r}")
    return parsers[kind]


def _metavar(kind: Any) -> str:
    return {int: "INT", float: "FLOAT", str: "TEXT", Path: "PATH"}.get(kind, "VALUE")


def parse_int(text: str) -> int:
    """An integer that fits in 64 bits."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not -(2**63) <= value < 2**63:
        raise argparse.ArgumentTypeError(f"must fit in 64 bits, got {text!r}")
    return value


def parse_float(text: str) -> float:
    """A finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _nullable(parse: Callable[[str], Any], optional: bool) -> Callable[[str], Any]:
    if not optional:
        return parse

    def parse_or_none(text: str) -> Any:
        return None if text.lower() in ("none", "null") else parse(text)

    return parse_or_none


def _list_of(parse: Callable[[str], Any]) -> Callable[[str], list[Any]]:
    def parse_items(text: str) -> list[Any]:  # "5,10,15" and "5 10 15" both work
        return [parse(part) for part in text.split(",") if part != ""] or [parse(text)]

    return parse_items


def _json_object(text: str) -> dict[str, Any]:
    from safelane.core.records import DuplicateKeyError, loads_json

    try:
        value = loads_json(text)
    except DuplicateKeyError as exc:
        raise argparse.ArgumentTypeError(f"{exc} in {text!r}") from None
    except (json.JSONDecodeError, RecursionError):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def _shortcut_type(short: Shortcut) -> Callable[[str], tuple[Any, ...]]:
    def parse(text: str) -> tuple[Any, ...]:
        try:
            return short.parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def _flag(name: str) -> str:
    return name.replace("_", "-")


def _escape(text: str) -> str:
    return " ".join(text.split()).replace("%", "%%")


def _show(value: Any) -> str:
    if isinstance(value, tuple | list):
        return ",".join(str(v) for v in value) or "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    return "none" if value is None else str(value)
