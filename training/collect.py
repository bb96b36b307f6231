"""``collect``: roll a policy out and publish the rollouts as a new immutable dataset version."""

from __future__ import annotations

import json
from dataclasses import dataclass

from safelane.core.options import Command, Session, flatten
from safelane.training.runtime.configs import BackendConfig, CollectConfig


@dataclass(frozen=True)
class CollectOptions:
    """Options of ``safelane collect``."""

    collection: CollectConfig = flatten()
    """What is recorded, and into which dataset."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""
    scale_out: BackendConfig = flatten(default_factory=BackendConfig)
    """Where the shards are recorded (the version is the same for every choice)."""


def run_command(options: CollectOptions, session: Session):
    """``safelane collect``: record and publish; returns the new version's manifest."""
    from safelane.datasets.opening import store_root
    from safelane.datasets.store import DatasetStore
    from safelane.training.stages.collection import collect

    store = DatasetStore(store_root(options.store))
    version = collect(options.collection, store, command=session.command_line, progress=session.progress,
                      backend=options.scale_out)
    return store.manifest(version)


COMMAND = Command(
    threads=True, kernels=True,
    config=CollectOptions, run=run_command, render=lambda manifest, options: manifest.id,
    to_json=lambda manifest: json.loads(manifest.to_json()),
    description="Roll a trained agent (greedy; the handcrafted shield active for safe variants, as in "
                "evaluation), the rule policy, uniformly random actions or your own policy out on the "
                "batched simulator and publish a new "
                "immutable version of a Parquet rollout dataset. Prints its id (NAME@vN).",
)
"""``safelane collect``."""
