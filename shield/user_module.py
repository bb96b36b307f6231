"""A user's own safety module (``train-agent --safety-module module:attribute``), held to the protocol.

:class:`~safelane.rl.agent.safety.SafetyModule` is what the trainer sees; this checks every verdict a
user's module returns (shapes, types, actions) behind the plug-in contract (:mod:`safelane.core.plugins`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError, UserCodeError
from safelane.core.plugins import are_actions, as_array, guarded, load_object, made_from, source_sha256
from safelane.rl.agent.safety import PostActionVerdict, PreActionVerdict
from safelane.rl.highway.config import HighwayConfig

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
        arr = guarded(f"safety module {self.spec}: {method}'s {field}", as_array(), value)
        if kind == "bool":
            ok, want = arr.dtype == np.bool_, "booleans"
        elif kind == "action":
            ok = are_actions(arr, n)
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
        verdict = self._call("post_action", states, actions, next_states, collisions)
        if verdict is None:
            return None
        n, m = len(actions), "post_action"
        next_obs, penalty = getattr(verdict, "next_obs", None), getattr(verdict, "penalty", None)
        if next_obs is not None:
            next_obs = guarded(f"safety module {self.spec}: post_action's next_obs", as_array(np.float32),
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
    made = made_from(spec, "safety module", obj, "pre_action", highway, "pre_action(states, actions)")
    return CheckedSafetyModule(spec, made, source_sha256(obj))
