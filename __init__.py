"""safelane: safe reinforcement learning for highway driving, from rollouts to a predictive shield.

The names below are the toolkit's entry points from Python (``docs/api.md`` shows each in use). They
are imported when first used, so ``import safelane`` stays light: it imports neither torch, numpy nor
the simulator. ``gymnasium.make("safelane/Highway-v0")`` works once ``safelane`` has been imported,
before or after gymnasium (the id is registered with a string entry point when gymnasium is imported).

>>> import safelane
>>> sorted(safelane.__all__)[:3]
['DatasetVersion', 'ENV_ID', 'Episode']
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "open_store": "safelane.datasets.opening:open_store",
    "open_dataset": "safelane.datasets.access:open_dataset",
    "DatasetVersion": "safelane.datasets.access:DatasetVersion",
    "Episode": "safelane.datasets.access:Episode",
    "WindowDataset": "safelane.predictor.torch_data:WindowDataset",
    "StreamingWindowDataset": "safelane.predictor.torch_data:StreamingWindowDataset",
    "TrainAgentConfig": "safelane.training.runtime.configs:TrainAgentConfig",
    "train_agent": "safelane.training.train_agent:train_agent",
    "load_agent": "safelane.training.runtime.agent_runs:load_agent",
    "load_predictor": "safelane.predictor.artifact:load_predictor",
    "SafetyShield": "safelane.shield.wrappers:SafetyShield",
    "PredictiveShield": "safelane.shield.predictive:PredictiveShield",
    "HandcraftedSafety": "safelane.rl.agent.safety:HandcraftedSafety",
    "risk_source": "safelane.shield.api:risk_source",
    "as_policy": "safelane.shield.agents:as_policy",
    "HighwayConfig": "safelane.rl.highway.config:HighwayConfig",
    "ENV_ID": "safelane.core.registration:ENV_ID",
}
"""Public name -> ``module:attribute`` it is imported from on first use."""

__all__ = ["__version__", *_EXPORTS]


def _version() -> str:
    from importlib import metadata  # ~0.05 s: read on first use, not by every command's start

    try:
        return metadata.version("safelane")
    except metadata.PackageNotFoundError:  # pragma: no cover - a source tree never installed
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        globals()[name] = _version()
        return globals()[name]
    target = _EXPORTS.get(name)
    if target is None:
        raise AttributeError(f"module 'safelane' has no attribute {name!r}")
    module, attribute = target.split(":")
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


importlib.import_module("safelane.core.registration").register_when_gymnasium_is_imported()
