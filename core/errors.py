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


class Interrupted(KeyboardInterrupt):
    """Ctrl-C with a word on what was kept: the CLI prints ``interrupted; <message>`` and exits 130.

    Args:
        message: what was kept (or that nothing was).
        kept: whether a checkpoint was kept that a resume continues from.
    """

    def __init__(self, message: str, kept: bool = False) -> None:
        super().__init__(message)
        self.kept = kept


def rerun_resumes(exc: KeyboardInterrupt, where: str) -> Interrupted:
    """An interrupt of a command that resumes by running it again: what was kept and how to go on.

    Args:
        exc: the interrupt (an :class:`Interrupted` says what its training stage kept).
        where: the directory whose finished stages are kept.
    """
    detail = f"{exc}; " if isinstance(exc, Interrupted) else ""
    return Interrupted(f"{detail}the finished stages are kept in {where}; run the same command again to "
                       "go on from there", kept=True)
