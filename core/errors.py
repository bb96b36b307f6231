"""Errors that safelane reports to users as one clear line.

Every package raises a subclass of :class:`SafelaneError` for bad input; the CLI prints its message
and exits non-zero, so a user never sees a traceback for a mistake in what they asked for.
"""

from __future__ import annotations


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type's name if the message is empty).

    For wrapping a library's error in one of ours, which must print as one line.
    """
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class SafelaneError(ValueError):
    """Base class of user-facing errors (bad configuration, bad input, corrupt files)."""


class ConfigError(SafelaneError):
    """A configuration value is out of range or inconsistent with another value."""


class ActionError(SafelaneError):
    """An action batch has the wrong shape, dtype or a value outside the action set."""


class EnvStateError(SafelaneError):
    """The environment was used out of order (for example stepped after its episode ended)."""


class UserCodeError(SafelaneError):
    """A user's own component (named ``module:attribute``) failed or broke its protocol."""
