"""Your own agent where a shield needs one: as the policy an oracle rolls, and its Q-values for ties.

What "your agent" may be is one of (:func:`as_policy`):

- an object with ``act(obs, states) -> actions`` (the project's policy protocol, batches of ``B``);
- an object with ``predict(obs, deterministic=True) -> (actions, state)``: a Stable-Baselines3 model,
  or an agent from ``safelane.load_agent``;
- a callable ``f(obs) -> actions`` on a batch of normalized observations.

Q-values for the shield's ties (:func:`q_values_of`) are a Stable-Baselines3 DQN's ``q_net``, a safelane
agent's ``q`` or a callable ``f(obs) -> (B, 8)``. Both are checked as plug-ins are (one line on a bad
answer or an exception).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError, UserCodeError
from safelane.core.plugins import are_actions, as_array, guarded
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states
from safelane.rl.highway.policies import Policy


class AdaptedPolicy:
    """Any agent as the policy protocol: ``act(obs, states)``, its actions checked.

    Args:
        agent: what :func:`as_policy` accepts.
        name: how errors name it.
    """

    def __init__(self, agent: Any, name: str) -> None:
        self.agent, self.name = agent, name
        if hasattr(agent, "act"):
            self._call = agent.act
        elif hasattr(agent, "predict"):
            self._call = lambda obs, states: agent.predict(obs, deterministic=True)[0]
        elif callable(agent):
            self._call = lambda obs, states: agent(obs)
        else:
            raise ConfigError(f"{name} must have act(obs, states), predict(obs) or be callable, got "
                              f"{type(agent).__name__}")

    def act(self, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """``(B,)`` int64 actions for normalized ``obs`` and physical ``states`` ``(B, 20)``."""
        actions = guarded(self.name, self._call, obs, states, convert=as_array())
        actions = actions.reshape(len(obs)) if actions.size == len(obs) else actions
        if not are_actions(actions, len(obs)):
            raise UserCodeError(f"{self.name} must return {len(obs)} integer actions in 0..{N_ACTIONS - 1}, "
                                f"got {actions.dtype} of shape {actions.shape}")
        return actions.astype(np.int64)


def as_policy(agent: Any, name: str = "policy") -> Policy:
    """``agent`` (an ``act`` policy, an SB3 model or safelane agent, or a callable on obs) as a policy."""
    return agent if isinstance(agent, AdaptedPolicy) else AdaptedPolicy(agent, name)


def q_values_of(agent: Any, config: HighwayConfig | None = None
                ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The shield's tie-break (``preference(states, rows)``) from an agent's Q-values.

    Args:
        agent: a Stable-Baselines3 DQN (its ``q_net``), a safelane agent (its ``q``) or a callable
            ``f(obs) -> (B, 8)`` on normalized observations.
        config: the highway whose observations the agent sees (the default one if None).
    """
    config = config or HighwayConfig()
    if hasattr(agent, "q_net") and hasattr(agent, "policy"):  # an SB3 DQN (or QR-DQN)
        q = _sb3_q_values(agent)
    elif hasattr(agent, "q"):
        q = agent.q
    elif callable(agent):
        q = agent
    else:
        raise ConfigError(f"q_values must be an SB3 DQN, a safelane agent or a callable, got "
                          f"{type(agent).__name__}")

    def preference(states: np.ndarray, rows: np.ndarray) -> np.ndarray:
        obs = normalize_states(states, config)
        out = guarded("q_values", q, obs, convert=as_array(np.float64))
        if out.shape != (len(states), N_ACTIONS) or not np.isfinite(out).all():
            raise UserCodeError(f"q_values must return finite values of shape ({len(states)}, {N_ACTIONS}), "
                                f"got shape {out.shape}")
        return out
    return preference


def _sb3_q_values(model: Any) -> Callable[[np.ndarray], np.ndarray]:
    """A Stable-Baselines3 DQN's Q-values on a batch of observations (no gradients)."""
    import torch

    def q(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            tensor, _ = model.policy.obs_to_tensor(obs)
            return model.q_net(tensor).cpu().numpy()
    return q
