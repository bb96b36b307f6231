"""Errors that safelane reports to users as one clear line.

Every package raises a subclass of :class:`SafelaneError` for bad input; the CLI prints its message
and exits non-zero, so a user never sees a traceback for a mistake in what they asked for.
"""

from __future__ import annotations


class SafelaneError(ValueError):
    """Base class of user-facing errors (bad configuration, bad input, corrupt files)."""


class ConfigError(SafelaneError):
    """A configuration value is out of range or inconsistent with another value."""


class ActionError(SafelaneError):
    """An action batch has the wrong shape, dtype or a value outside the action set."""


class EnvStateError(SafelaneError):
    """The environment was used out of order (for example stepped after its episode ended)."""
