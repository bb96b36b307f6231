"""A user's own component, named on the command line as ``module:attribute``.

This is the one place safelane runs code it did not ship, and only code the user named: the module
is imported (the working directory first on the path, as ``python -m`` would), the attribute is looked
up, and a class or factory is called with the highway config. What was used is recorded in the
provenance as its ``module:attribute`` and the sha256 of the module's source file.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import os
import re
import sys
from typing import Any

import numpy as np

from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError, UserCodeError
from safelane.rl.highway.config import HighwayConfig

from .agent_runs import NamedPolicy

SPEC = re.compile(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*")
"""What ``module:attribute`` looks like (dotted names on both sides)."""


def is_spec(text: str) -> bool:
    """Whether ``text`` names a user object (``module:attribute``).

    >>> is_spec("examples.policies:Cautious"), is_spec("rule"), is_spec("a:b:c")
    (True, False, False)
    """
    return SPEC.fullmatch(text) is not None


def check_spec(text: str, what: str, builtin: tuple[str, ...]) -> None:
    """ConfigError unless ``text`` is one of ``builtin`` or a ``module:attribute``."""
    if text not in builtin and not is_spec(text):
        raise ConfigError(f"{what} must be {', '.join(builtin)} or module:attribute of your own, "
                          f"got {text!r}")


def load_object(spec: str, what: str) -> Any:
    """The object ``module:attribute`` names (its module imported, the working directory on the path)."""
    if not is_spec(spec):
        raise ConfigError(f"{what} {spec!r} is not module:attribute")
    module_name, attribute = spec.split(":")
    cwd = os.getcwd()
    if cwd not in sys.path:
        sys.path.insert(0, cwd)
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"{what} {spec}: cannot import {module_name} ({exc})") from None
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
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


class CheckedPolicy:
    """A user's policy held to the protocol: its failures and bad actions end in one line.

    Args:
        spec: its ``module:attribute``.
        policy: the object with ``act(obs, states)``.
    """

    def __init__(self, spec: str, policy: Any) -> None:
        self.spec, self.policy = spec, policy

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """The policy's actions, checked: ``(B,)`` integers in 0..7."""
        try:
            actions = np.asarray(self.policy.act(obs, states))
        except Exception as exc:  # the user's code: reported in one line, not as our traceback
            raise UserCodeError(f"policy {self.spec} failed: {type(exc).__name__}: {exc}") from None
        if actions.shape != (len(obs),) or not np.issubdtype(actions.dtype, np.integer) or \
                (len(actions) and (actions.min() < 0 or actions.max() >= N_ACTIONS)):
            raise UserCodeError(f"policy {self.spec} must return {len(obs)} integer actions in "
                                f"0..{N_ACTIONS - 1}, got {actions.dtype} of shape {actions.shape}")
        return actions.astype(np.int64)


def user_policy(spec: str, highway: HighwayConfig) -> tuple[NamedPolicy, str | None]:
    """A user's policy (``act(obs, states) -> actions``), checked, and the sha256 of its source.

    The attribute is the policy itself, or a class or factory that makes it: from the highway config
    if it takes an argument, else from nothing.
    """
    obj = load_object(spec, "policy")
    factory = obj
    if isinstance(obj, type) or not callable(getattr(obj, "act", None)):
        if not callable(obj):
            raise ConfigError(f"policy {spec} has no act(obs, states) method and cannot be called")
        args = (highway,) if _accepts(obj, highway) else ()
        try:
            obj = obj(*args)
        except Exception as exc:  # the user's code: its failure is reported in one line
            raise UserCodeError(f"policy {spec}({type(highway).__name__}) failed: "
                                f"{type(exc).__name__}: {exc}") from None
        if not callable(getattr(obj, "act", None)):
            raise ConfigError(f"policy {spec} made a {type(obj).__name__}, which has no act(obs, states)")
    return NamedPolicy(spec, CheckedPolicy(spec, obj), False, highway), source_sha256(factory)


def _accepts(factory: Any, argument: Any) -> bool:
    """Whether ``factory`` can be called with ``argument`` (by its signature; True if it has none)."""
    try:
        inspect.signature(factory).bind(argument)
    except TypeError:
        return False
    except ValueError:  # no signature to inspect (some built-ins)
        return True
    return True
