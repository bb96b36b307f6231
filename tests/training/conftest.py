"""Fixtures the pipeline tests share: one predictor fitted on the session's rollout store.

Built once per test session (it costs seconds); tests read it and write only into their own
``tmp_path``. The store itself (``rollout_store``) and ``publish`` are in ``tests/conftest.py``.
"""

from __future__ import annotations

import pytest

from safelane.datasets.store import DatasetStore


@pytest.fixture(scope="session")
def point_fit(rollout_store, tmp_path_factory):
    """A GRU of 8 fitted on ``roll@v1`` for one epoch (its :class:`FitSummary`)."""
    from safelane.training.runtime.configs import FitConfig
    from safelane.training.stages.fitting import fit_rnn

    return fit_rnn(FitConfig("roll", hidden=8, max_epochs=1), DatasetStore(rollout_store),
                   tmp_path_factory.mktemp("point-fit"), progress=False)
