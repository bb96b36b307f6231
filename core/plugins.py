"""The plug-in contract: how safelane runs a user's own component, named as ``module:attribute``.

This is the one place safelane runs code it did not ship, and only code the user named: the module
is imported (the working directory first on the path, as ``python -m`` would), the attribute is looked
up, and a class or factory is called with the highway config. Every call into it runs behind
:func:`guarded` (docs/reliability.md, "The plug-in contract"): it gets copies, what it prints goes to
stderr, and a failure or an exit ends the command in one line. What was used is recorded in the
provenance as its ``module:attribute`` and the sha256 of the module's source file (:func:`source_sha256`).

The checked wrappers live beside what they stand for: policies in
:mod:`safelane.training.runtime.user_code`, risk sources, predictors and safety modules in
:mod:`safelane.shield`.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import os
import sys
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from safelane.core.checks import is_object_spec
from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError, UserCodeError, first_line
from safelane.core.fileio import sha256_file


def load_object(spec: str, what: str) -> Any:
    """The object ``module:attribute`` names (its module imported, the working directory on the path).

    The import runs inside the guard (:func:`guarded`): a module that does not compile, raises or exits
    while it is imported ends the command in one line, and what it prints goes to stderr.
    """
    if not is_object_spec(spec):
        raise ConfigError(f"{what} {spec!r} is not module:attribute")
    module_name, attribute = spec.split(":")
    cwd = os.getcwd()
    if cwd not in sys.path:
        sys.path.insert(0, cwd)
    try:
        obj: Any = guarded(f"{what} {spec}", importlib.import_module, module_name, where=" to import")
    except UserCodeError as exc:
        missing = exc.__cause__.name if isinstance(exc.__cause__, ModuleNotFoundError) else None
        if missing is not None and (module_name + ".").startswith(missing + "."):  # the named module itself
            raise ConfigError(f"{what} {spec}: cannot import {module_name} ({exc.__cause__})") from None
        raise
    for part in attribute.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"{what} {spec}: {module_name} has no attribute {attribute}")
        obj = getattr(obj, part)
    return obj


def source_sha256(obj: Any) -> str | None:
    """sha256 of the source file of the module that defines ``obj`` (None if it has none)."""
    module = inspect.getmodule(obj)
    try:
        path = inspect.getsourcefile(module) if module is not None else None
    except TypeError:  # a built-in module
        path = None
    if path is None or not os.path.isfile(path):
        return None
    return sha256_file(path)


def handed(value: Any) -> Any:
    """What a plug-in is handed in place of ``value``: a copy it may change without changing ours.

    Arrays are copied (a policy that writes into its ``states`` must not change the recorded data or
    blind the shield that reads them next); a named tuple (a risk query) is copied field by field, and
    an object whose class sets ``handed_as_copy`` (the simulator) is handed its ``copy()``. Anything
    else is passed as it is.
    """
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, tuple) and hasattr(type(value), "_fields"):
        return type(value)(*(handed(v) for v in value))
    if getattr(type(value), "handed_as_copy", False):
        return value.copy()
    if isinstance(value, dict):
        return {k: handed(v) for k, v in value.items()}
    return value


def guarded(who: str, function: Callable[..., Any], *args: Any, where: str = "",
            convert: Callable[[Any], Any] | None = None) -> Any:
    """``convert(function(*args))`` run as a user's code: behind the plug-in contract (docs/reliability.md).

    ``function`` gets copies of ``args`` (:func:`handed`); what it prints goes to stderr, so a command's
    stdout (its ``--json``) stays ours; ``convert`` (turning its result into arrays) runs inside the
    guard. An exception or a ``SystemExit`` becomes a :class:`UserCodeError`, one line
    ``WHO failed[ WHERE]: …``; a ``KeyboardInterrupt`` stays an interrupt (exit 130).
    """
    try:
        with _stdout_to_stderr():
            out = function(*(handed(a) for a in args))
            return out if convert is None else convert(out)
    except SystemExit as exc:
        raise UserCodeError(f"{who} exited{where} (SystemExit({exc.code!r})); a plug-in returns or "
                            "raises, it does not end the command") from None
    except Exception as exc:  # the user's code: reported in one line, not as our traceback
        raise UserCodeError(f"{who} failed{where}: {type(exc).__name__}: {first_line(exc)}") from exc


_REDIRECT_LOCK = threading.Lock()
_redirect: list = [0, None]
"""Nesting depth of :func:`_stdout_to_stderr` across threads, and the stdout it saved."""


@contextlib.contextmanager
def _stdout_to_stderr():
    """``sys.stdout`` pointed at stderr while any thread runs user code.

    Nested and concurrent calls restore it once, when the last one ends (``contextlib.redirect_stdout``
    in two threads at once can leave stdout pointed at stderr for good).
    """
    with _REDIRECT_LOCK:
        if _redirect[0] == 0:
            _redirect[1], sys.stdout = sys.stdout, sys.stderr
        _redirect[0] += 1
    try:
        yield
    finally:
        with _REDIRECT_LOCK:
            _redirect[0] -= 1
            if _redirect[0] == 0:
                sys.stdout = _redirect[1]


def as_array(dtype: Any = None) -> Callable[[Any], np.ndarray]:
    """An array converter (of ``dtype``); a ragged list or a failing ``__array__`` raises in the guard."""
    return lambda out: np.asarray(out, dtype=dtype)


def are_actions(arr: np.ndarray, n: int) -> bool:
    """Whether ``arr`` is ``n`` integer actions in 0..N_ACTIONS-1."""
    return arr.shape == (n,) and np.issubdtype(arr.dtype, np.integer) and \
        (arr.size == 0 or 0 <= arr.min() <= arr.max() < N_ACTIONS)


def _accepts(factory: Any, argument: Any) -> bool:
    """Whether ``factory`` can be called with ``argument`` (by its signature; True if it has none)."""
    try:
        inspect.signature(factory).bind(argument)
    except TypeError:
        return False
    except ValueError:  # no signature to inspect (some built-ins)
        return True
    return True


def made_from(spec: str, what: str, obj: Any, needs: str, highway: Any, signature: str) -> Any:
    """``obj``, or what the class / factory ``obj`` makes (from ``highway`` if it takes an argument)."""
    if not isinstance(obj, type) and callable(getattr(obj, needs, None)):
        return obj
    if not callable(obj):
        raise ConfigError(f"{what} {spec} has no {signature} method and cannot be called")
    args = (highway,) if _accepts(obj, highway) else ()
    made = guarded(f"{what} {spec}({'HighwayConfig' if args else ''})", obj, *args)
    if not callable(getattr(made, needs, None)):
        raise ConfigError(f"{what} {spec} made a {type(made).__name__}, which has no {signature}")
    return made
