"""A user's own policy, named on the command line as ``module:attribute`` (``--policy``).

It runs behind the plug-in contract (:mod:`safelane.core.plugins`); the other plug-ins (risk sources,
predictors, safety modules) are checked in :mod:`safelane.shield`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import UserCodeError
from safelane.core.plugins import are_actions, as_array, guarded, load_object, made_from, source_sha256
from safelane.rl.highway.config import HighwayConfig

from .agent_runs import NamedPolicy, rule_policy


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
        actions = guarded(f"policy {self.spec}", self.policy.act, obs, states, convert=as_array())
        if not are_actions(actions, len(obs)):
            raise UserCodeError(f"policy {self.spec} must return {len(obs)} integer actions in "
                                f"0..{N_ACTIONS - 1}, got {actions.dtype} of shape {actions.shape}")
        return actions.astype(np.int64)


def user_policy(spec: str, highway: HighwayConfig) -> tuple[NamedPolicy, str | None]:
    """A user's policy (``act(obs, states) -> actions``), checked, and the sha256 of its source.

    The attribute is the policy itself, or a class or factory that makes it: from the highway config
    if it takes an argument, else from nothing.
    """
    obj = load_object(spec, "policy")
    policy = made_from(spec, "policy", obj, "act", highway, "act(obs, states)")
    return NamedPolicy(spec, CheckedPolicy(spec, policy), False, highway), source_sha256(obj)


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
