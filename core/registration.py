"""``safelane/Highway-v0`` in gymnasium's registry, from ``import safelane`` and without the simulator.

The spec names its entry points as strings (``module:Class``), so registering imports neither the
simulator nor numba; gymnasium imports :mod:`safelane.rl.highway.env` when the env is made. Since
``import safelane`` must stay light, gymnasium itself is not imported for it either: a post-import hook
registers the id the moment gymnasium is imported, or at once if it already is.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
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
    """Register :data:`ENV_ID` now if gymnasium is imported, else right after it is."""
    if "gymnasium" in sys.modules:
        register(sys.modules["gymnasium"])
    elif not any(isinstance(f, _AfterGymnasium) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())


class _AfterGymnasium(importlib.abc.MetaPathFinder):
    """Finds gymnasium as the other finders do, and registers the env once its module has run.

    A post-import hook of a dozen lines rather than ``wrapt``'s: importing ``wrapt`` imports asyncio,
    which cost every command ~0.1 s of start-up (``python -X importtime cli.py record --help``).
    """

    def find_spec(self, name: str, path=None, target=None):  # noqa: D102 - the finder protocol
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)  # once: the real spec comes from the finders after this one
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.loader is not None:
            spec.loader = _RegisteringLoader(spec.loader)
        return spec


class _RegisteringLoader(importlib.abc.Loader):
    """gymnasium's own loader, then :func:`register`; the module keeps its own loader."""

    def __init__(self, loader: importlib.abc.Loader) -> None:
        self.loader = loader

    def create_module(self, spec):  # noqa: D102 - the loader protocol
        return self.loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:  # noqa: D102 - the loader protocol
        module.__loader__ = module.__spec__.loader = self.loader
        self.loader.exec_module(module)
        register(module)
