"""A user's own component, named on the command line as ``module:attribute``.

This is the one place safelane runs code it did not ship, and only code the user named: the module
is imported (the working directory first on the path, as ``python -m`` would), the attribute is looked
up, and a class or factory is called with the highway config. What was used is recorded in the
provenance as its ``module:attribute`` and the sha256 of the module's source file.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.checks import is_object_spec
from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError, UserCodeError, first_line
from safelane.core.fileio import sha256_file
from safelane.predictor.config import MAX_STEPS
from safelane.rl.agent.risk import RiskQuery
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.sim import HighwaySim

from .agent_runs import NamedPolicy, rule_policy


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
    blind the shield that reads them next); a :class:`RiskQuery` is copied field by field, its
    simulator included (:meth:`HighwaySim.copy`). Anything else is passed as it is.
    """
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, RiskQuery):
        return RiskQuery(*(handed(v) for v in value))
    if isinstance(value, HighwaySim):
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


def _array(dtype: Any = None) -> Callable[[Any], np.ndarray]:
    """An array converter (of ``dtype``); a ragged list or a failing ``__array__`` raises in the guard."""
    return lambda out: np.asarray(out, dtype=dtype)


def _are_actions(arr: np.ndarray, n: int) -> bool:
    """Whether ``arr`` is ``n`` integer actions in 0..N_ACTIONS-1."""
    return arr.shape == (n,) and np.issubdtype(arr.dtype, np.integer) and \
        (arr.size == 0 or 0 <= arr.min() <= arr.max() < N_ACTIONS)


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
        actions = guarded(f"policy {self.spec}", self.policy.act, obs, states, convert=_array())
        if not _are_actions(actions, len(obs)):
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
    made = guarded(f"{what} {spec}({'HighwayConfig' if args else ''})", obj, *args)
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
        ok = isinstance(meta, dict) and all(bounded_steps(meta.get(k)) for k in ("history", "horizon"))
        if not ok:
            raise ConfigError(f"predictor {spec} needs metadata with integers 'history' and 'horizon' in "
                              f"1..{MAX_STEPS}, got {_steps_of(meta)}")
        self.spec, self.predictor, self.sha256, self.path = spec, predictor, sha256, spec
        self.metadata = {"history": meta["history"], "horizon": meta["horizon"], "source": spec}

    def predict(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The predictor's ``(n, k, 20)`` states, checked."""
        out = guarded(f"predictor {self.spec}", self.predictor.predict, states, actions,
                      convert=_array(np.float32))
        want = (len(states), self.metadata["horizon"], states.shape[-1])
        if out.shape != want or not np.isfinite(out).all():
            raise UserCodeError(f"predictor {self.spec} must return finite states of shape {want}, "
                                f"got shape {out.shape}")
        return out


def bounded_steps(value: Any) -> bool:
    """Whether ``value`` is a history or horizon a run can hold: an integer in 1..MAX_STEPS.

    A plug-in's ``history`` sizes every window the shield keeps (``num_envs x history x 20``): unbounded,
    ``10**8`` would grow to gigabytes before its first call.
    """
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and 1 <= value <= MAX_STEPS


def _steps_of(meta: Any) -> str:
    if not isinstance(meta, dict):
        return f"metadata {type(meta).__name__}"
    return ", ".join(f"{k} {meta.get(k)!r}" for k in ("history", "horizon"))


def user_predictor(spec: str, highway: HighwayConfig) -> CheckedPredictor:
    """A user's k-step predictor (``predict(states, actions)`` and ``metadata``), checked."""
    obj = load_object(spec, "predictor")
    made = _made(spec, "predictor", obj, "predict", highway, "predict(states, actions)")
    return CheckedPredictor(spec, made, source_sha256(obj))


POLICIES_FILE = "policies.json"
"""What an ``evaluate`` or ``record`` report's policies were, beside its ``config.yaml``."""


def write_policies(out: os.PathLike, agents: list[tuple[str, str]], policy: str, sha256: str | None) -> None:
    """Write ``POLICIES_FILE`` into ``out``: what each policy of a report was.

    Each agent's name and run directory, and the ``policy`` option's policy: ``rule``, or a user's
    ``module:attribute`` with its source's sha256.
    """
    import json

    from safelane.core.fileio import write_text_atomic

    entries = [{"policy": name, "run": run} for name, run in agents]
    if policy != "agent":
        own = {"policy": policy, "source_sha256": sha256}
        entries.append({"policy": "rule"} if policy == "rule" else own)
    write_text_atomic(Path(out) / POLICIES_FILE, json.dumps(entries, indent=2) + "\n")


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


RESERVED_MODULE_NAMES = ("handcrafted", "dynamic")
"""Names of safelane's own modules (a run's ``overrides_<name>`` columns must stay distinct)."""


class CheckedSafetyModule:
    """A user's safety module held to :class:`~safelane.rl.agent.safety.SafetyModule`.

    Its ``name`` must be a lower-case identifier other than safelane's own modules' (it names the
    ``overrides_<name>`` and ``violations_<name>`` columns of ``metrics.csv``) and its ``penalty`` a
    finite R >= 0; every verdict is checked for its shapes, types and actions, and a failure inside
    the user's code ends the command in one line.

    Args:
        spec: its ``module:attribute``.
        module: the object with ``pre_action``, ``post_action``, ``episode_start``, ``arrays``, ``load``.
        sha256: its source's digest, what a run records as ``safety_module_sha256``.
    """

    def __init__(self, spec: str, module: Any, sha256: str | None) -> None:
        name, penalty = getattr(module, "name", None), getattr(module, "penalty", None)
        if not isinstance(name, str) or not name.isidentifier() or name != name.lower() or \
                name in RESERVED_MODULE_NAMES:
            raise ConfigError(f"safety module {spec} needs a name: a lower-case identifier other than "
                              f"{' and '.join(RESERVED_MODULE_NAMES)}, got {name!r}")
        if isinstance(penalty, bool) or not isinstance(penalty, (int, float)) or not 0 <= penalty < np.inf:
            raise ConfigError(f"safety module {spec} needs a penalty R >= 0 (a number), got {penalty!r}")
        for method in ("pre_action", "post_action", "episode_start", "arrays", "load"):
            if not callable(getattr(module, method, None)):
                raise ConfigError(f"safety module {spec} has no {method} method (see SafetyModule)")
        self.spec, self.module, self.sha256 = spec, module, sha256
        self.name, self.penalty = name, float(penalty)

    def _call(self, method: str, *args: Any) -> Any:
        return guarded(f"safety module {self.spec}", getattr(self.module, method), *args,
                       where=f" in {method}")

    def _rows(self, method: str, field: str, value: Any, n: int, kind: str) -> np.ndarray:
        """``value`` as ``(n,)`` of ``kind`` (``bool``, ``action`` or ``float``), or a one-line error."""
        arr = guarded(f"safety module {self.spec}: {method}'s {field}", _array(), value)
        if kind == "bool":
            ok, want = arr.dtype == np.bool_, "booleans"
        elif kind == "action":
            ok = _are_actions(arr, n)
            want = f"integer actions in 0..{N_ACTIONS - 1}"
        else:
            ok = np.issubdtype(arr.dtype, np.number) and not np.isnan(arr).any()
            want = "numbers (no NaN)"
        if arr.shape != (n,) or not ok:
            raise UserCodeError(f"safety module {self.spec}: {method}'s {field} must be {n} {want}, "
                                f"got {arr.dtype} of shape {arr.shape}")
        return arr.astype({"bool": np.bool_, "action": np.int64, "float": np.float64}[kind])

    def pre_action(self, states: np.ndarray, actions: np.ndarray):
        """The module's verdict on the chosen actions, checked (None: it has no pre-action check)."""
        from safelane.rl.agent.safety import PreActionVerdict

        verdict = self._call("pre_action", states, actions)
        if verdict is None:
            return None
        n, m = len(actions), "pre_action"
        field = lambda name: _field(self, verdict, name)  # noqa: E731
        return PreActionVerdict(self._rows(m, "unsafe", field("unsafe"), n, "bool"),
                                self._rows(m, "replacement", field("replacement"), n, "action"),
                                self._rows(m, "margin_m", field("margin_m"), n, "float"))

    def post_action(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray,
                    collisions: np.ndarray):
        """The module's verdict on the transitions, checked (None: it has no post-action check)."""
        from safelane.rl.agent.safety import PostActionVerdict

        verdict = self._call("post_action", states, actions, next_states, collisions)
        if verdict is None:
            return None
        n, m = len(actions), "post_action"
        next_obs, penalty = getattr(verdict, "next_obs", None), getattr(verdict, "penalty", None)
        if next_obs is not None:
            next_obs = guarded(f"safety module {self.spec}: post_action's next_obs", _array(np.float32),
                               next_obs)
            if next_obs.shape != next_states.shape or not np.isfinite(next_obs).all():
                raise UserCodeError(f"safety module {self.spec}: post_action's next_obs must be finite "
                                    f"{next_states.shape}, got shape {next_obs.shape}")
        if penalty is not None:
            penalty = self._rows(m, "penalty", penalty, n, "float")
        exclusive = getattr(verdict, "exclusive", True)
        if not isinstance(exclusive, (bool, np.bool_)):
            raise UserCodeError(f"safety module {self.spec}: post_action's exclusive must be a bool")
        return PostActionVerdict(self._rows(m, "violation", _field(self, verdict, "violation"), n, "bool"),
                                 self._rows(m, "margin_m", _field(self, verdict, "margin_m"), n, "float"),
                                 next_obs, bool(exclusive), penalty)

    def episode_start(self, mask: np.ndarray) -> None:
        """Tell the module which environments begin an episode."""
        self._call("episode_start", mask)

    def arrays(self) -> dict[str, np.ndarray]:
        """The module's state for the run's checkpoint: a dict of numeric arrays."""
        arrays = self._call("arrays")
        if not isinstance(arrays, dict) or not all(
                isinstance(k, str) and isinstance(v, np.ndarray) and v.dtype.kind in "biuf"
                for k, v in arrays.items()):
            raise UserCodeError(f"safety module {self.spec}: arrays() must return a dict of numeric "
                                "numpy arrays by name")
        return arrays

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore the module's state from a checkpoint."""
        self._call("load", arrays)


def _field(checked: CheckedSafetyModule, verdict: Any, name: str) -> Any:
    if not hasattr(verdict, name):
        raise UserCodeError(f"safety module {checked.spec} returned a {type(verdict).__name__} without "
                            f"{name} (return safelane.rl.agent.safety.PreActionVerdict / PostActionVerdict)")
    return getattr(verdict, name)


def user_safety_module(spec: str, highway: HighwayConfig) -> CheckedSafetyModule:
    """A user's safety module (:class:`~safelane.rl.agent.safety.SafetyModule`), checked."""
    obj = load_object(spec, "safety module")
    made = _made(spec, "safety module", obj, "pre_action", highway, "pre_action(states, actions)")
    return CheckedSafetyModule(spec, made, source_sha256(obj))
