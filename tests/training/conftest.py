"""Fixtures the pipeline tests share: one small rollout store and one predictor fitted on it.

Built once per test session (each costs seconds); tests read them and write only into their own
``tmp_path``.
"""

from __future__ import annotations

import pytest

from safelane.datasets.rollouts import episodes_to_columns, statistics
from safelane.datasets.store import DatasetStore
from safelane.rl.agent.oracle import Oracle
from safelane.rl.agent.rollout import record_episodes
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import RulePolicy


def publish(store: DatasetStore, name: str, episodes: int, seed: int, mutate=None, oracle_samples=0) -> str:
    """Record ``episodes`` rule-policy episodes (``seed``) and publish them as ``name`` (one file)."""
    cfg = HighwayConfig()
    oracle = Oracle(RulePolicy(cfg), oracle_samples, horizon=5, seed=seed) if oracle_samples else None
    eps = record_episodes(RulePolicy(cfg), episodes, cfg, num_envs=episodes, seed=seed, oracle=oracle)
    columns, bounds = episodes_to_columns(eps, 0)
    if mutate is not None:
        mutate(columns)
    entry = store.write_file(name, columns, bounds)
    provenance = {"highway": cfg.to_dict()}
    if oracle_samples:
        provenance["oracle"] = {"samples": oracle_samples, "horizon": 5, "seed": seed}
    return store.publish(name, [entry], [], statistics(columns), provenance, "2026-01-01T00:00:00+00:00")


@pytest.fixture(scope="session")
def rollout_store(tmp_path_factory):
    """A store holding ``roll@v1`` (24 rule episodes, seed 0) and ``other@v1`` (12, seed 500)."""
    root = tmp_path_factory.mktemp("rollouts")
    store = DatasetStore(root)
    publish(store, "roll", 24, seed=0)
    publish(store, "other", 12, seed=500)
    return root


@pytest.fixture(scope="session")
def point_fit(rollout_store, tmp_path_factory):
    """A GRU of 8 fitted on ``roll@v1`` for one epoch (its :class:`FitSummary`)."""
    from safelane.training.stages.configs import FitConfig
    from safelane.training.stages.fitting import fit_rnn

    return fit_rnn(FitConfig("roll", hidden=8, max_epochs=1), DatasetStore(rollout_store),
                   tmp_path_factory.mktemp("point-fit"), progress=False)
