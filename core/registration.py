"""``safelane/Highway-v0`` in gymnasium's registry, from ``import safelane`` and without the simulator.

The spec names its entry points as strings (``module:Class``), so registering imports neither the
simulator nor numba; gymnasium imports :mod:`safelane.rl.highway.env` when the env is made. Since
``import safelane`` must stay light, gymnasium itself is not imported for it either: a post-import hook
(``wrapt``) registers the id the moment gymnasium is imported, or at once if it already is.
"""

from __future__ import annotations

import sys
from types import ModuleType
from typing import Final

ENV_ID: Final = "safelane/Highway-v0"
"""The gymnasium id of the highway (single env and ``vector_entry_point``)."""

ENV_MODULE: Final = "safelane.rl.highway.env"
"""The module that defines both envs (imported by gymnasium on ``make``)."""

MAX_EPISODE_STEPS: Final = 200
"""The spec's ``max_episode_steps``: the default highway's ``episode_steps`` (a test keeps them equal).
gymnasium's ``TimeLimit`` truncates at it, so an env made with a config of longer episodes needs their
length as ``gymnasium.make(..., max_episode_steps=N)``; shorter ones end by themselves first."""


def register(gym: ModuleType) -> None:
    """Register :data:`ENV_ID` with ``gym`` (gymnasium) unless it is registered (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=f"{ENV_MODULE}:HighwayEnv",
                     vector_entry_point=f"{ENV_MODULE}:HighwayVectorEnv",
                     max_episode_steps=MAX_EPISODE_STEPS, disable_env_checker=False)


def register_when_gymnasium_is_imported() -> None:
    """Register :data:`ENV_ID` now if gymnasium is imported, else as soon as it is."""
    if "gymnasium" in sys.modules:
        register(sys.modules["gymnasium"])
        return
    from wrapt import register_post_import_hook

    register_post_import_hook(register, "gymnasium")
