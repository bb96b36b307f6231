"""A version from Python: episodes that match the store's rows, a seeded sampler, tables."""

import numpy as np
import pytest

from safelane.core.errors import ConfigError
from safelane.datasets.access import EPISODES_PER_READ, open_dataset
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states


def test_episodes_are_the_rows_of_the_version_in_step_order(rollout_store):
    version = open_dataset("roll", store=str(rollout_store))
    assert version.ident == "roll@v1" and len(version) == 24
    table = version.to_arrow()
    episodes = list(version.iterate_episodes())
    assert [e.episode_id for e in episodes] == version.episode_ids.tolist()
    assert sum(len(e) for e in episodes) == table.num_rows
    e = episodes[3]
    rows = table.filter(table.column("episode_id").to_numpy() == e.episode_id).sort_by("step")
    state = np.stack(rows.column("state").to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(e.states[:-1], state)
    np.testing.assert_array_equal(e.states[-1], rows.column("next_state").to_numpy(zero_copy_only=False)[-1])
    np.testing.assert_array_equal(e.actions, rows.column("action").to_numpy())
    np.testing.assert_allclose(e.observations, normalize_states(e.states, HighwayConfig()), rtol=1e-6)
    assert e.seed == rows.column("seed").to_numpy()[0]
    assert e.terminated == bool(rows.column("terminated").to_numpy()[-1])
    assert np.abs(e.observations).max() < 2 < 100 < np.abs(e.states).max()  # unit scale against metres


def test_iteration_reads_a_bounded_number_of_episodes_at_a_time(rollout_store, monkeypatch):
    version = open_dataset("roll", store=str(rollout_store))
    asked = []
    read = version.store.read_table
    monkeypatch.setattr(version.store, "read_table", lambda v, episodes=None: asked.append(episodes) or
                        read(v, episodes=episodes))
    monkeypatch.setattr("safelane.datasets.access.EPISODES_PER_READ", 5)
    assert len(list(version.iterate_episodes())) == 24
    assert [len(a) for a in asked] == [5, 5, 5, 5, 4] and EPISODES_PER_READ == 64


def test_the_sampler_is_seeded_and_draws_distinct_episodes(rollout_store):
    version = open_dataset("roll", store=str(rollout_store))
    a = [e.episode_id for e in version.sample_episodes(6, seed=3)]
    assert a == [e.episode_id for e in version.sample_episodes(6, seed=3)] and len(set(a)) == 6
    assert a != [e.episode_id for e in version.sample_episodes(6, seed=4)]
    with pytest.raises(ConfigError, match=r"n \(roll@v1 has 24 episodes\) must be in 0..24, got 25"):
        version.sample_episodes(25)


def test_tables_in_pandas_and_polars_hold_every_row(rollout_store):
    version = open_dataset("other@v1", store=str(rollout_store))
    rows = version.to_arrow().num_rows
    assert len(version.to_pandas()) == rows == version.to_polars().height
    assert "DatasetVersion('other@v1', 12 episodes" in repr(version)
