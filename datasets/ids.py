"""Dataset ids: ``name@vN`` for a version, bare ``name`` for its latest (one parse/format pair).

>>> parse_id("rollouts@v3")
DatasetId(name='rollouts', version=3)
>>> str(parse_id("rollouts"))
'rollouts'
"""

from __future__ import annotations

import re
from typing import NamedTuple

from safelane.core.errors import SafelaneError

NAME_PATTERN = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
"""Dataset names: lowercase letters, digits, ``_`` and ``-``; no dots or slashes, so a name is
always one directory inside the store and can never climb out of it."""


class DatasetIdError(SafelaneError):
    """A dataset id or name is malformed."""


class DatasetId(NamedTuple):
    """A parsed id; ``version`` is None for "the latest version"."""

    name: str
    version: int | None

    def __str__(self) -> str:
        return self.name if self.version is None else f"{self.name}@v{self.version}"


def check_name(name: str) -> str:
    """Return ``name`` if it is a valid dataset name, else raise :class:`DatasetIdError`."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):

        raise DatasetIdError(f"invalid dataset name {name!r}: use 1-64 lowercase letters, digits, "
                             "'_' or '-', starting with a letter or digit")
    return name


def parse_id(text: str) -> DatasetId:
    """Parse ``name`` or ``name@vN`` (N >= 1)."""
    name, sep, version = str(text).partition("@")
    if not sep:
        return DatasetId(check_name(name), None)
    check_name(name) if name else _bad(text)
    if not re.fullmatch(r"v[1-9][0-9]*", version):
        _bad(text)
    return DatasetId(name, int(version[1:]))


def _bad(text: str) -> None:
    raise DatasetIdError(f"malformed dataset id {text!r}: expected NAME or NAME@vN (e.g. rollouts@v3)")
