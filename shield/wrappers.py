"""A safety module as a gymnasium wrapper, so any learner (SB3, CleanRL, …) trains behind the shield.

:class:`SafetyShield` checks each action before it reaches the env, on the physical state of the
current step, with a :class:`~safelane.rl.agent.safety.SafetyModule` (the paper's handcrafted module
by default): an unsafe action is replaced by the module's choice (the time-to-collision action, the
paper's a_safe). By default it only shields: rewards are the env's, so an evaluation behind it
measures the same returns as one without. With ``penalty=R`` (training) the learner is punished as the
paper's trainer punishes its agent, within what a wrapper can do: the learner records the action it
chose, so an overridden step returns at most ``-R`` (the trainer stores that pair as a ``-R`` sample),
and a step whose next state breaks the module's rule (or collides) returns at most ``-R`` too.

A :class:`~safelane.shield.predictive.PredictiveShield` works here too (any risk source; the
oracle clones the env's own simulator).

``info`` gains ``override`` (the action was replaced), ``action`` (what was executed),
``policy_action`` (what the learner chose),
``shield_margin_m`` (the rule margin of the chosen action's predicted outcome) and
``shield_violation`` (the module's post-action verdict).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from safelane.core.errors import ConfigError
from safelane.rl.agent.config import SafetyConfig
from safelane.rl.agent.safety import HandcraftedSafety, SafetyModule

TRAINING_PENALTY = SafetyConfig().handcraft_penalty
"""R_handcraft of the paper's trainer: ``SafetyShield(env, penalty=TRAINING_PENALTY)`` punishes as it does."""


class SafetyShield(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shield ``safelane/Highway-v0`` (the single env) with a safety module.

    Args:
        env: the env (``gymnasium.make("safelane/Highway-v0")``), wrapped or not.
        shield: the safety module (a ``safelane.PredictiveShield``, your own); the handcrafted one on
            the env's highway config by default.
        penalty: the punishment R of an overridden or violating step (its reward becomes at most
            ``-penalty``), for training behind it (the trainer's is :data:`TRAINING_PENALTY`); None (the
            default) leaves rewards alone.
        module: the older name of ``shield``.
    """

    def __init__(self, env: gym.Env, shield: SafetyModule | None = None, penalty: float | None = None, *,
                 module: SafetyModule | None = None) -> None:
        if shield is not None and module is not None:
            raise ConfigError("give shield or module (its older name), not both")
        module = shield if shield is not None else module
        # the module is not recorded: gymnasium deep-copies what it records, and a shield may hold an
        # agent, an oracle's simulator copies or an onnxruntime session
        gym.utils.RecordConstructorArgs.__init__(self, penalty=penalty)
        super().__init__(env)
        config = getattr(env.unwrapped, "config", None)
        if module is None and config is None:
            raise ConfigError("SafetyShield wraps safelane/Highway-v0 (an env with a highway config)")
        if penalty is not None and not penalty >= 0:
            raise ConfigError(f"penalty must be >= 0 or None, got {penalty}")
        self.module = module if module is not None else HandcraftedSafety(config, penalty or 0.0)
        self.penalty = penalty
        self.overrides = 0
        """Actions replaced since the wrapper was made (all episodes)."""
        self._state: np.ndarray | None = None

    def reset(self, **kwargs: Any):
        """Reset the env and remember its physical state."""
        obs, info = self.env.reset(**kwargs)
        self._state = np.asarray(info["state"], dtype=np.float64)[None]
        self.module.episode_start(np.ones(1, dtype=bool))
        if hasattr(self.module, "attach") and hasattr(self.env.unwrapped, "sim"):  # a predictive shield
            self.module.attach(self.env.unwrapped.sim, np.zeros(1, dtype=np.int64))
        return obs, info

    def step(self, action):
        """Check ``action``, execute it or its replacement, and punish as the class docstring says."""
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        chosen = int(action)
        verdict = self.module.pre_action(self._state, np.array([chosen], dtype=np.int64))
        override = verdict is not None and bool(verdict.unsafe[0])
        executed = int(verdict.replacement[0]) if override else chosen
        self.overrides += override
        obs, reward, terminated, truncated, info = self.env.step(executed)
        next_state = np.asarray(info["state"], dtype=np.float64)[None]
        post = self.module.post_action(self._state, np.array([executed], dtype=np.int64), next_state,
                                       np.array([bool(info["collision"])]))
        violation = post is not None and bool(post.violation[0])
        if self.penalty is not None and (override or violation):
            reward = min(float(reward), -float(self.penalty))
        self._state = next_state
        info = {**info, "override": override, "action": executed, "policy_action": chosen,
                "shield_violation": violation,
                "shield_margin_m": float(verdict.margin_m[0]) if verdict is not None else float("nan")}
        return obs, reward, terminated, truncated, info
