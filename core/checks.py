"""One range check for every config: the bound in the message is the bound that is checked.

>>> check_range("episodes", 0, at_least=1)
Traceback (most recent call last):
...
safelane.core.errors.ConfigError: episodes must be >= 1, got 0
>>> check_range("epsilon", 0.5, at_least=0.0, at_most=1.0)   # in [0, 1]: passes
>>> check_range("lr", 2.0, above=0.0, at_most=1.0)
Traceback (most recent call last):
...
safelane.core.errors.ConfigError: lr must be in (0, 1], got 2.0
>>> check_range("fps", float("nan"), at_least=0.1, at_most=120.0)
Traceback (most recent call last):
...
safelane.core.errors.ConfigError: fps must be in [0.1, 120], got nan
"""

from __future__ import annotations

import re
from collections.abc import Iterable

from safelane.core.errors import ConfigError, SafelaneError

Number = int | float


def check_range(name: str, value: Number, *, at_least: Number | None = None, above: Number | None = None,
                at_most: Number | None = None, below: Number | None = None,
                error: type[SafelaneError] = ConfigError) -> None:
    """Raise ``error("NAME must be BOUND, got VALUE")`` unless ``value`` is within the bounds given.

    NaN is never within bounds. Integer bounds on both sides read ``in a..b``; others ``>= a``, ``> a``,
    ``<= b``, ``< b`` or an interval such as ``in [a, b)`` (floats printed with ``%g``).
    """
    ok = (at_least is None or value >= at_least) and (above is None or value > above) and \
        (at_most is None or value <= at_most) and (below is None or value < below)
    if not ok:
        raise error(f"{name} must be {bound_text(at_least, above, at_most, below)}, got {value}")


MAX_NUM_ENVS = 1 << 16
"""Most environments stepped in one batch: each holds about 2 KB of simulator state and a policy's
arrays, so 65,536 take some hundreds of MB; more would be sized by a typo, not by a machine."""
MAX_BATCH = 1 << 20
"""Most windows or transitions in one training batch."""

MAX_SEED = 2**63 - 1
"""The largest seed an episode may have: datasets record seeds as int64, and the simulator's streams
are seeded from them exactly (a larger one would wrap to a negative seed that no rerun can replay)."""


def check_seeds(name: str, first: int, count: int = 1) -> None:
    """Refuse seeds ``first .. first + count - 1`` unless all lie in ``0..MAX_SEED`` (before any work).

    >>> check_seeds("seed", 2**63 - 8, 8)
    >>> try:
    ...     check_seeds("seed", 2**63 - 1, 8)
    ... except ConfigError as exc:
    ...     print(str(exc)[:50])
    seed must be in 0..9223372036854775800 for 8 seeds
    """
    count = max(int(count), 1)
    top = MAX_SEED - (count - 1)
    if not 0 <= first <= top:
        plural = f" for {count} seeds (seed + {count - 1} must fit in 64 bits: a dataset records int64 " \
            "seeds)" if count > 1 else ""
        raise ConfigError(f"{name} must be in 0..{top}{plural}, got {first}")


def check_fields(obj: object, names: Iterable[str], *, error: type[SafelaneError] = ConfigError,
                 **bounds: Number) -> None:
    """:func:`check_range` on the attributes ``names`` of ``obj`` (each named as itself)."""
    for name in names:
        check_range(name, getattr(obj, name), error=error, **bounds)


def bound_text(at_least: Number | None = None, above: Number | None = None, at_most: Number | None = None,
               below: Number | None = None) -> str:
    """The bounds as a message reads them.

    >>> bound_text(at_least=1), bound_text(at_least=0, at_most=200), bound_text(above=0.0, at_most=1.0)
    ('>= 1', 'in 0..200', 'in (0, 1]')
    """
    low, high = (at_least, "[", ">=") if above is None else (above, "(", ">"), \
        (at_most, "]", "<=") if below is None else (below, ")", "<")
    if low[0] is None and high[0] is None:
        raise ValueError("check_range needs a bound")
    if high[0] is None:
        return f"{low[2]} {_number(low[0])}"
    if low[0] is None:
        return f"{high[2]} {_number(high[0])}"
    if low[1] == "[" and high[1] == "]" and all(isinstance(v, int) for v in (low[0], high[0])):
        return f"in {low[0]}..{high[0]}"
    return f"in {low[1]}{_number(low[0])}, {_number(high[0])}{high[1]}"


def _number(value: Number) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


OBJECT_SPEC = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
"""What ``module:attribute`` (a user's own object) looks like: dotted names on both sides."""


def is_object_spec(text: str) -> bool:
    """Whether ``text`` names a user's object (``module:attribute``).

    >>> is_object_spec("examples.policies:TimeGap"), is_object_spec("rule"), is_object_spec("a:b:c")
    (True, False, False)
    """
    return OBJECT_SPEC.fullmatch(text) is not None


def check_object_spec(text: str, what: str, builtin: tuple[str, ...]) -> None:
    """ConfigError unless ``text`` is one of ``builtin`` or a ``module:attribute``."""
    if text not in builtin and not is_object_spec(text):
        choices = f"{', '.join(builtin)} or module:attribute of your own" if builtin else "module:attribute"
        raise ConfigError(f"{what} must be {choices}, got {text!r}")


def require_modules(what: str, modules: Iterable[str], extra: str | None) -> None:
    """ConfigError ``WHAT needs A, B: pip install 'safelane[EXTRA]'`` unless every module is installed."""
    import importlib.util

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise ConfigError(f"{what} needs {', '.join(missing)}: pip install 'safelane[{extra}]'")
