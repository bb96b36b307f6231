"""The optional oracle columns (schema 2.1): recorded beside unchanged transitions, read back by row,
aligned with the predictor's windows, checked by validate and refused when tampered with."""

from __future__ import annotations

import numpy as np
import pytest

from safelane.core.episode import episode_starts
from safelane.core.errors import ConfigError
from safelane.datasets.errors import StoreError
from safelane.datasets.rollouts import statistics
from safelane.datasets.schema import ORACLE_COLUMNS, SCHEMA_VERSION
from safelane.datasets.store import DatasetStore
from safelane.datasets.validate import validate
from safelane.predictor.data import load_windows
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect

RULE = {"episodes": 6, "policy": "rule", "num_envs": 3}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = DatasetStore(tmp_path_factory.mktemp("oracle") / "store")
    collect(CollectConfig("plain", **RULE), store, progress=False)
    collect(CollectConfig("orc", oracle_samples=8, oracle_horizon=3, **RULE), store, progress=False)
    return store


def test_the_oracle_adds_columns_and_changes_no_transition(store):
    with_oracle = store.read_table("orc@v1")
    assert with_oracle.drop_columns(list(ORACLE_COLUMNS)).equals(store.read_table("plain@v1"))
    cols = store.read_arrays("orc@v1", ORACLE_COLUMNS)
    n = with_oracle.num_rows
    assert cols["oracle_p_within"].shape == (n,) and cols["oracle_p_step"].shape == (n, 3)
    assert cols["oracle_mean_future"].shape == (n, 60)
    probs = np.concatenate([cols["oracle_p_within"], cols["oracle_p_step"].ravel()])
    assert ((probs >= 0) & (probs <= 1)).all()
    # within k is at least every single step; a share of at most 8 surviving copies has a denominator <= 8
    assert (cols["oracle_p_within"] >= cols["oracle_p_step"].max(axis=1) - 1e-6).all()
    p = cols["oracle_p_within"].astype(np.float64)[:, None] * np.arange(1, 9)
    assert (np.abs(p - np.round(p)) < 1e-4).any(axis=1).all()
    manifest = store.manifest("orc@v1")
    assert manifest.provenance["oracle"] == {"samples": 8, "horizon": 3, "seed": 0}
    assert manifest.schema_version == SCHEMA_VERSION and validate(store, "orc@v1") == []


def test_windows_find_the_oracle_row_of_their_last_history_step(store):
    data = load_windows(store, "orc@v1", history=4, horizon=3)
    index = np.arange(len(data.windows))
    oracle, batch = data.oracle_windows(index), data.windows.get(index)
    # the ego's step is deterministic given the executed action, which every copy takes first
    np.testing.assert_allclose(oracle.mean_future[:, 0, :2], batch.targets[:, 0, :2], atol=1e-3)
    assert oracle.samples == 8 and oracle.p_step.shape == (len(index), 3)
    assert load_windows(store, "orc@v1", history=4, horizon=2).oracle_windows(index[:5]) is None
    assert load_windows(store, "plain@v1", history=4, horizon=3).oracle is None


def test_a_child_must_match_its_parent_on_oracle_columns(store):
    with pytest.raises(ConfigError, match="has no oracle columns"):
        collect(CollectConfig("plain", parent="plain@v1", oracle_samples=4, **RULE), store, progress=False)
    with pytest.raises(ConfigError, match="oracle horizon 3"):
        collect(CollectConfig("orc", parent="orc@v1", oracle_samples=4, oracle_horizon=5, **RULE), store,
                progress=False)
    child = collect(CollectConfig("orc", parent="orc@v1", oracle_samples=4, oracle_horizon=3, seed=9,
                                  **RULE), store, progress=False)
    assert validate(store, child) == [] and len(store.manifest(child).files) == 2


@pytest.mark.parametrize("bad", ["probability", "nan_future"])
def test_tampered_oracle_values_are_found_and_refused(store, bad):
    table = store.read_table("orc@v1")
    columns = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.schema.names}
    for name in ("state", "next_state"):
        columns[name] = np.stack(columns[name])
    for name in ("traffic_dx", "traffic_y", "traffic_v"):
        rows = [np.asarray(r, np.float32) for r in columns[name]]
        columns[name] = (np.concatenate(rows), np.r_[0, np.cumsum([len(r) for r in rows])])
    for name in ORACLE_COLUMNS[1:]:
        columns[name] = np.stack(columns[name])
    if bad == "probability":
        columns["oracle_p_within"] = columns["oracle_p_within"] + 1.5
    else:
        columns["oracle_mean_future"][0, 0] = np.nan
    episode = columns["episode_id"]
    bounds = [*episode_starts(episode).tolist(), len(episode)]
    name = f"tampered-{bad.replace('_', '-')}"
    entry = store.write_file(name, columns, bounds)
    provenance = {**store.manifest("orc@v1").provenance}
    version = store.publish(name, [entry], [], statistics(columns), provenance, "2026-12-16T00:00:00+00:00")
    assert any("oracle" in p for p in validate(store, version))
    with pytest.raises(StoreError, match="oracle columns"):
        load_windows(store, version, history=4, horizon=3)


def test_mcap_export_carries_the_transitions_not_the_oracle(store, tmp_path):
    from safelane.datasets.mcap_versions import export_mcap_version, import_mcap_version

    export_mcap_version(store, "orc@v1", tmp_path / "orc.mcap")
    back = import_mcap_version(store, "reimported", tmp_path / "orc.mcap")
    assert store.read_table(back).equals(store.read_table("plain@v1"))
    assert "oracle" not in store.manifest(back).provenance and validate(store, back) == []
