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
import sys
from typing import Any

import numpy as np

from safelane.core.checks import is_object_spec
from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError, UserCodeError
from safelane.rl.highway.config import HighwayConfig

from .agent_runs import NamedPolicy, rule_policy


def load_object(spec: str, what: str) -> Any:
    """The object ``module:attribute`` names (its module imported, the working directory on the path)."""
    if not is_object_spec(spec):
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
    policy = _made(spec, "policy", obj, "act", highway, "act(obs, states)")
    return NamedPolicy(spec, CheckedPolicy(spec, policy), False, highway), source_sha256(obj)


def _accepts(factory: Any, argument: Any) -> bool:
    """Whether ``factory`` can be called with ``argument`` (by its signature; True if it has none)."""
    try:
        inspect.signature(factory).bind(argument)
    except TypeError:
        return False
    except ValueError:  # no signature to inspect (some built-ins)
        return True
    return True


def _made(spec: str, what: str, obj: Any, needs: str, highway: HighwayConfig, signature: str) -> Any:
    """``obj``, or what the class / factory ``obj`` makes (from ``highway`` if it takes an argument)."""
    if not isinstance(obj, type) and callable(getattr(obj, needs, None)):
        return obj
    if not callable(obj):
        raise ConfigError(f"{what} {spec} has no {signature} method and cannot be called")
    args = (highway,) if _accepts(obj, highway) else ()
    try:
        made = obj(*args)
    except Exception as exc:  # the user's code: reported in one line
        raise UserCodeError(f"{what} {spec}({'HighwayConfig' if args else ''}) failed: "
                            f"{type(exc).__name__}: {exc}") from None
    if not callable(getattr(made, needs, None)):
        raise ConfigError(f"{what} {spec} made a {type(made).__name__}, which has no {signature}")
    return made


class CheckedPredictor:
    """A user's k-step predictor held to :class:`~safelane.rl.agent.learned_safety.KStepPredictor`.

    Its ``metadata`` must give ``history`` and ``horizon`` (positive integers); each ``predict`` must
    return finite ``(n, horizon, 20)`` states. ``sha256`` is its source file's, what a run records as
    ``predictor_sha256``.

    Args:
        spec: its ``module:attribute``.
        predictor: the object with ``predict(states, actions)`` and ``metadata``.
        sha256: its source's digest.
    """

    def __init__(self, spec: str, predictor: Any, sha256: str | None) -> None:
        meta = getattr(predictor, "metadata", None)
        ok = isinstance(meta, dict) and all(isinstance(meta.get(k), int) and not isinstance(meta.get(k), bool)
                                            and meta[k] >= 1 for k in ("history", "horizon"))
        if not ok:
            raise ConfigError(f"predictor {spec} needs metadata with positive integers 'history' and "
                              "'horizon'")
        self.spec, self.predictor, self.sha256, self.path = spec, predictor, sha256, spec
        self.metadata = {"history": meta["history"], "horizon": meta["horizon"], "source": spec}

    def predict(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The predictor's ``(n, k, 20)`` states, checked."""
        try:
            out = np.asarray(self.predictor.predict(states, actions), dtype=np.float32)
        except Exception as exc:  # the user's code
            raise UserCodeError(f"predictor {self.spec} failed: {type(exc).__name__}: {exc}") from None
        want = (len(states), self.metadata["horizon"], states.shape[-1])
        if out.shape != want or not np.isfinite(out).all():
            raise UserCodeError(f"predictor {self.spec} must return finite states of shape {want}, "
                                f"got shape {out.shape}")
        return out


def user_predictor(spec: str, highway: HighwayConfig) -> CheckedPredictor:
    """A user's k-step predictor (``predict(states, actions)`` and ``metadata``), checked."""
    obj = load_object(spec, "predictor")
    made = _made(spec, "predictor", obj, "predict", highway, "predict(states, actions)")
    return CheckedPredictor(spec, made, source_sha256(obj))


def named_policy(policy: str) -> tuple[NamedPolicy, str | None] | None:
    """What a command's ``policy`` option names, unless it is ``agent`` (None then).

    The ``rule`` baseline, or a user's ``module:attribute`` on the default highway; with the sha256 of
    the user's source (None for ``rule``).
    """
    if policy == "agent":
        return None
    if policy == "rule":
        return rule_policy(), None
    return user_policy(policy, HighwayConfig())
