"""The versioned store: ids, publish, lineage, readers, validation and its failure modes."""

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from safelane.datasets.errors import StoreError
from safelane.datasets.ids import DatasetIdError, parse_id
from safelane.datasets.store import DatasetStore
from safelane.datasets.validate import diff, validate
from safelane.datasets.windows import SequenceWindows
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect

from ..conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[2]


def rule_collect(store, episodes=12, **kw):
    return collect(CollectConfig("rollouts", episodes=episodes, policy="rule", num_envs=6, **kw), store,
                   progress=False)


@pytest.mark.parametrize("text", ["rollouts@v", "@v1", "../x", "a/b", "Rollouts", "r@v0", "r@1", "",
                                  "r@v1@v2"])
def test_malformed_ids_are_refused(text):
    with pytest.raises(DatasetIdError):
        parse_id(text)


def test_publish_read_and_lineage(tmp_path):
    store = DatasetStore(tmp_path)
    v1 = rule_collect(store)
    v2 = rule_collect(store, parent=v1, seed=100)
    assert (v1, v2) == ("rollouts@v1", "rollouts@v2")
    m1, m2 = store.manifest(v1), store.manifest(v2)
    assert m2.parents == [v1] and m1.files[0] in m2.files        # the parent's file is referenced
    assert m2.episodes == 24 and m2.rows == m1.rows + m2.files[1].rows
    df = store.read_pandas("rollouts")                            # bare name = latest
    assert len(df) == m2.rows
    assert df["episode_id"].nunique() == 24 and df["episode_id"].max() == 23
    assert df["state"].iloc[0].shape == (20,) and df["state"].iloc[0].dtype == np.float32
    assert (df["traffic_dx"].map(len) == df["n_traffic"]).all()
    assert validate(store, v2) == []
    d = diff(store, v1, v2)
    assert d["files_shared"] == 1 and d["rows"] == [m1.rows, m2.rows]
    assert m2.provenance["policy"] == "rule" and m2.provenance["code_version"]
    assert set(m2.statistics["features"]) >= {"ego_v", "FC_dx"}


def test_same_policy_and_seed_give_identical_content_hashes(tmp_path):
    a, b = DatasetStore(tmp_path / "a"), DatasetStore(tmp_path / "b")
    assert store_sha(a, rule_collect(a)) == store_sha(b, rule_collect(b))


def store_sha(store, version):
    return [f.sha256 for f in store.manifest(version).files]


def test_flipped_byte_is_reported_and_refused(tmp_path):
    store = DatasetStore(tmp_path)
    v1 = rule_collect(store)
    path = Path(store.local_files(v1)[0])
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    problems = validate(store, v1)
    assert len(problems) == 1 and "sha256" in problems[0]
    with pytest.raises(StoreError, match="sha256"):
        store.read_table(v1)


def test_unknown_names_versions_and_parents(tmp_path):
    store = DatasetStore(tmp_path)
    with pytest.raises(StoreError, match="unknown dataset"):
        store.manifest("rollouts")
    v1 = rule_collect(store)
    with pytest.raises(StoreError, match="unknown version"):
        store.manifest("rollouts@v7")
    with pytest.raises(StoreError, match="unknown"):
        rule_collect(store, parent="rollouts@v9")
    with pytest.raises(StoreError, match="not a version of"):
        collect(CollectConfig("other", episodes=2, policy="rule", parent=v1), store, progress=False)


def test_manifest_cannot_point_outside_the_dataset(tmp_path):
    store = DatasetStore(tmp_path)
    v1 = rule_collect(store)
    mpath = tmp_path / "rollouts" / "manifests" / "v1.json"
    data = json.loads(mpath.read_text())
    data["files"][0]["path"] = "../../../etc/passwd"
    mpath.write_text(json.dumps(data))
    with pytest.raises(StoreError, match="outside"):
        store.read_table(v1)


def test_newer_major_format_is_refused(tmp_path):
    store = DatasetStore(tmp_path)
    rule_collect(store)
    mpath = tmp_path / "rollouts" / "manifests" / "v1.json"
    data = json.loads(mpath.read_text())
    data["schema_version"] = "3.0"
    mpath.write_text(json.dumps(data))
    with pytest.raises(StoreError, match="upgrade safelane"):
        store.manifest("rollouts@v1")


def test_concurrent_publishers_get_distinct_valid_versions(tmp_path):
    store = DatasetStore(tmp_path)
    ids, errors = [], []

    def work(seed):
        try:
            ids.append(rule_collect(DatasetStore(tmp_path), episodes=6, seed=seed))
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(s,)) for s in (1, 2, 3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert sorted(ids) == ["rollouts@v1", "rollouts@v2", "rollouts@v3"]
    assert all(validate(store, v) == [] for v in ids)


def test_sigkilled_collector_leaves_no_version_and_the_next_collect_works(tmp_path):
    import os
    import signal
    import time

    store = DatasetStore(tmp_path)
    v1 = rule_collect(store)
    code = ("import sys, os, time\n"
            "import safelane.datasets.store as s\n"
            "orig = s.DatasetStore.publish\n"
            "def slow(self, *a, **k):\n"
            "    open(sys.argv[2], 'w').close(); time.sleep(60)\n"   # files written, manifest not yet
            "s.DatasetStore.publish = slow\n"
            "from safelane.training.stages.collection import collect\n"
            "from safelane.training.runtime.configs import CollectConfig\n"
            "collect(CollectConfig('rollouts', episodes=6, policy='rule', num_envs=6, seed=5),"
            " s.DatasetStore(sys.argv[1]), progress=False)\n")
    flag = tmp_path / "files-written"
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path), str(flag)])
    deadline = time.time() + 120
    while not flag.exists() and time.time() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert store.versions("rollouts") == [1]
    assert validate(store, v1) == []
    v2 = rule_collect(store, seed=6)
    assert v2 == "rollouts@v2" and validate(store, v2) == []


def test_windows_from_a_version_never_cross_episodes(tmp_path):
    store = DatasetStore(tmp_path)
    v1 = rule_collect(store, episodes=8)
    cols = store.read_arrays(v1, ("episode_id", "state", "next_state", "action"))
    w = SequenceWindows.build(cols["episode_id"], cols["state"], cols["next_state"], cols["action"],
                              history=10, horizon=5)
    batch = w.get(np.arange(len(w)))
    assert batch.states.shape == (len(w), 10, 20) and batch.targets.shape == (len(w), 5, 20)
    assert (batch.actions >= 0).all()                          # closing states never act
    # consecutive history states and targets follow each other inside one episode
    first = w.get(np.array([0]))
    ep0 = cols["episode_id"] == cols["episode_id"][0]
    np.testing.assert_array_equal(first.states[0], cols["state"][ep0][:10])
    np.testing.assert_array_equal(first.targets[0], cols["state"][ep0][10:15])
    train, val, test = w.split(seed=0)
    parts = [set(w.window_episode[p]) for p in (train, val, test)]
    assert not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
    assert len(train) + len(val) + len(test) == len(w)
    np.testing.assert_array_equal(w.split(seed=0)[0], train)


def test_duckdb_and_polars_read_a_version_from_its_file_list(tmp_path):
    duckdb = pytest.importorskip("duckdb")
    pl = pytest.importorskip("polars")
    store = DatasetStore(tmp_path)
    v1 = rule_collect(store)
    files = store.local_files(v1)
    rows = store.manifest(v1).rows
    assert duckdb.sql(f"SELECT count(*) FROM read_parquet({files!r})").fetchall()[0][0] == rows
    assert pl.scan_parquet(files).select(pl.len()).collect().item() == rows


@pytest.mark.parametrize("args", [
    ("datasets", "show", "rollouts@v"), ("datasets", "show", "@v1"), ("datasets", "show", "../x"),
    ("datasets", "show", "nope"), ("collect", "--policy", "rule", "--episodes", "2", "--dataset", "../x"),
    ("collect", "--policy", "rule", "--episodes", "2", "--dataset", "r", "--parent", "r@v4"),
])
def test_cli_bad_ids_are_one_line(tmp_path, args):
    store = tmp_path / "store"
    r = cli(*args, "--store", store)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not store.exists() or not any(store.iterdir())  # nothing was created, inside or beside it
    assert [p.name for p in tmp_path.iterdir()] in ([], ["store"])


def test_readme_duckdb_and_polars_snippet_runs(tmp_path):
    duckdb = pytest.importorskip("duckdb")
    pl = pytest.importorskip("polars")
    store = DatasetStore(tmp_path)
    v1 = rule_collect(store, episodes=4)
    files = store.local_files(v1)
    df = store.read_pandas(v1)
    mean, crashes = duckdb.sql(f"SELECT avg(reward), sum(collision::INT) FROM read_parquet({files!r})"
                               ).fetchall()[0]
    assert mean == pytest.approx(df["reward"].mean(), rel=1e-5) and crashes == df["collision"].sum()
    per_episode = pl.scan_parquet(files).group_by("episode_id").agg(pl.col("reward").sum()).collect()
    assert per_episode.height == 4


def test_files_of_schema_1_read_with_the_state_columns_renamed(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    store = DatasetStore(tmp_path)
    rule_collect(store, episodes=4)
    table = store.read_table("rollouts@v1")
    legacy = {"state": "obs", "next_state": "next_obs"}
    old = table.rename_columns([legacy.get(n, n) for n in table.schema.names])
    sink = pa.BufferOutputStream()
    pq.write_table(old, sink)
    back = store.parse_file(sink.getvalue(), "old file")
    assert back.schema.names == table.schema.names and back.equals(table)


def test_files_of_schema_2_1_read_with_the_attribution_columns_filled(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from safelane.datasets.schema import ADDED_IN_2_2

    store = DatasetStore(tmp_path)
    rule_collect(store, episodes=8)
    table = store.read_table("rollouts@v1")
    collided = np.asarray(table.column("collision"))
    assert collided.any()
    causes = np.asarray(table.column("collision_cause").to_pylist(), dtype=object)
    assert (causes[collided] != "none").all() and (causes[~collided] == "none").all()
    sink = pa.BufferOutputStream()
    pq.write_table(table.drop_columns(list(ADDED_IN_2_2)), sink)
    back = store.parse_file(sink.getvalue(), "a 2.1 file")
    assert back.schema.names == table.schema.names
    assert back.drop_columns(list(ADDED_IN_2_2)).equals(table.drop_columns(list(ADDED_IN_2_2)))
    assert back.column("cost").to_pylist() == table.column("rule_violation").cast(pa.float32()).to_pylist()
    assert back.column("collision_cause").to_pylist() == ["unknown" if c else "none" for c in collided]
    assert back.column("ego_responsible").null_count == back.num_rows
    assert set(back.column("collision_vehicle").to_pylist()) == {-1}
