"""filter / split / merge / compact: new versions that validate, share files, carry lineage."""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from safelane.core.errors import ConfigError
from safelane.datasets.lifecycle import compact_version, filter_version, merge_versions, split_version
from safelane.datasets.rollouts import merge_statistics, table_statistics
from safelane.datasets.store import DatasetStore
from safelane.datasets.validate import diff, validate
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect

from ..faults.conftest import cli


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """roll@v1 (24 episodes, 3 files of 8) and other@v1 (5 episodes, ids 0..4 like roll's)."""
    root = tmp_path_factory.mktemp("lifecycle")
    store = DatasetStore(root)
    cfg = CollectConfig("roll", episodes=24, policy="rule", num_envs=8, episodes_per_shard=8, seed=3)
    collect(cfg, store, progress=False)
    collect(CollectConfig("other", episodes=5, policy="rule", num_envs=5, seed=77), store, progress=False)
    return root


@pytest.fixture
def store(source, tmp_path) -> DatasetStore:
    shutil.copytree(source, tmp_path / "s")
    return DatasetStore(tmp_path / "s")


def episode_rows(store, ident):
    """{episode id: (steps, rewards)} of a version."""
    frame = store.read_pandas(ident)
    return {int(e): (g["step"].to_numpy(), g["reward"].to_numpy()) for e, g in frame.groupby("episode_id")}


def same_rows(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k][0], b[k][0]) and np.array_equal(a[k][1], b[k][1])
                                        for k in a)


def test_filter_keeps_what_the_predicate_says_and_shares_whole_files(store):
    index = store.episodes("roll@v1").to_pandas()
    first_file = set(index.loc[index["file"] == 0, "episode_id"])
    new = filter_version(store, "roll@v1", f"episode_id <= {max(first_file)} and length >= 1")
    assert new == "roll-filtered@v1" and validate(store, new) == []   # its own name by default
    assert store.resolve("roll") == store.resolve("roll@v1")           # a bare name keeps meaning the source
    m, src = store.manifest(new), store.manifest("roll@v1")
    assert m.files == [src.files[0]] and m.parents == []            # shared (linked), nothing written
    same = filter_version(store, "roll@v1", f"episode_id <= {max(first_file)}", as_name="roll")
    assert same == "roll@v2" and store.manifest(same).files == [src.files[0]]   # asked for: the next version
    assert m.provenance["operation"]["sources"] == ["roll@v1"] and store.lineage(new) == [new, "roll@v1"]
    assert same_rows(episode_rows(store, new), {k: v for k, v in episode_rows(store, "roll@v1").items()
                                                if k in first_file})
    long_ones = filter_version(store, "roll@v1", "length > 150", as_name="long")
    kept = set(index.loc[index["length"] > 150, "episode_id"])
    assert set(store.episodes(long_ones).column("episode_id").to_pylist()) == kept
    assert validate(store, long_ones) == []
    collided = index.loc[index["length"] > 150, "collision"].sum()
    assert store.manifest(long_ones).statistics["collisions"] == collided
    out = diff(store, "roll@v1", long_ones)
    assert out["relation"] == f"{long_ones} = filter(roll@v1, where=length > 150)"
    assert out["episodes_only_in_a"] == 24 - len(kept) and out["episodes_only_in_b"] == 0


def test_filter_that_keeps_nothing_publishes_nothing(store):
    with pytest.raises(ConfigError, match="no episode would be left"):
        filter_version(store, "roll@v1", "length > 100000")
    assert store.versions("roll") == [1]


def test_split_partitions_the_episodes_by_seed(store):
    ids = split_version(store, "roll@v1", (0.5, 0.25, 0.25), seed=4)
    assert ids == ["roll-train@v1", "roll-val@v1", "roll-test@v1"]
    parts = [set(store.episodes(i).column("episode_id").to_pylist()) for i in ids]
    assert [len(p) for p in parts] == [12, 6, 6] and set.union(*parts) == set(range(24))
    assert not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
    assert all(validate(store, i) == [] for i in ids)
    rows = episode_rows(store, "roll@v1")
    for i, p in zip(ids, parts, strict=True):
        assert same_rows(episode_rows(store, i), {k: rows[k] for k in p})
        assert store.lineage(i) == [i, "roll@v1"]
    again = split_version(store, "roll@v1", (0.5, 0.25, 0.25), seed=4, prefix="again")
    other = split_version(store, "roll@v1", (0.5, 0.5), seed=5, prefix="other-seed")
    assert set(store.episodes(again[0]).column("episode_id").to_pylist()) == parts[0]
    assert set(store.episodes(other[0]).column("episode_id").to_pylist()) != parts[0]
    with pytest.raises(ConfigError, match="summing to 1"):
        split_version(store, "roll@v1", (0.5, 0.4), seed=0)


def test_merge_renumbers_overlapping_ids_and_links_shared_files(store, tmp_path):
    merged = merge_versions(store, ["roll@v1", "other@v1"], "both")
    m = store.manifest(merged)
    assert validate(store, merged) == [] and m.rows == store.manifest("roll@v1").rows + \
        store.manifest("other@v1").rows
    assert m.provenance["operation"]["episode_id_shift"] == [0, 24]
    assert sorted(store.episodes(merged).column("episode_id").to_pylist()) == list(range(29))
    rows, other = episode_rows(store, merged), episode_rows(store, "other@v1")
    assert same_rows({k - 24: v for k, v in rows.items() if k >= 24}, other)
    roll_files = {f.sha256 for f in store.manifest("roll@v1").files}
    assert roll_files <= {f.sha256 for f in m.files}                  # roll's files shared ...
    shared = store.manifest("roll@v1").files[0]
    assert os.stat(store.file_path("roll", shared)).st_ino == os.stat(store.file_path("both", shared)).st_ino
    assert diff(store, "roll@v1", merged)["relation"].startswith(f"{merged} = merge(roll@v1, other@v1")
    # disjoint ids: kept, and every file shared (nothing rewritten)
    index = store.episodes("roll@v1").to_pandas()
    low = filter_version(store, "roll@v1", f"episode_id <= {index.loc[index.file == 0, 'episode_id'].max()}",
                         as_name="low")
    high = filter_version(store, "roll@v1", f"episode_id >= {index.loc[index.file == 2, 'episode_id'].min()}",
                          as_name="high")
    joined = merge_versions(store, [low, high], "joined")
    assert store.manifest(joined).provenance["operation"]["episode_id_shift"] == [0, 0]
    assert store.manifest(joined).files == store.manifest(low).files + store.manifest(high).files
    assert validate(store, joined) == []


def test_merge_refuses_other_columns_or_highways(store):
    m = store.manifest("other@v1")
    path = Path(store.root) / "other" / "manifests" / "v1.json"
    path.write_text(path.read_text().replace('"dt_s": 1.0', '"dt_s": 0.5'))
    with pytest.raises(ConfigError, match="differ in their highway"):
        merge_versions(store, ["roll@v1", "other@v1"], "both")
    assert store.versions("both") == [] and m.rows > 0
    with pytest.raises(ConfigError, match="named twice would repeat every episode"):
        merge_versions(store, ["roll@v1", "roll"], "both")


def test_compact_gathers_small_files(store):
    new = compact_version(store, "roll@v1", target_mb=100)
    assert len(store.manifest(new).files) == 1 and validate(store, new) == []
    assert same_rows(episode_rows(store, new), episode_rows(store, "roll@v1"))
    sixth_mb = store.manifest("roll@v1").bytes / 6e6
    small = compact_version(store, "roll@v1", target_mb=sixth_mb, as_name="small")
    assert len(store.manifest(small).files) >= 5 and validate(store, small) == []


def test_merged_statistics_equal_those_of_the_whole(store):
    tables = [store.read_file(store.resolve("roll@v1"), e) for e in store.manifest("roll@v1").files]
    import pyarrow as pa

    whole = table_statistics(pa.concat_tables(tables))
    parts = merge_statistics([(t.num_rows, table_statistics(t)) for t in tables])
    assert parts.keys() == whole.keys()
    for name, s in whole["features"].items():
        for k in ("mean", "std", "min", "max"):
            assert parts["features"][name][k] == pytest.approx(s[k], rel=1e-9, abs=1e-9), (name, k)
    for key in ("action_counts", "overrides", "collisions", "truncations", "collision_causes",
                "responsible_collisions"):
        assert parts[key] == whole[key], key


def test_a_kill_before_the_manifest_leaves_no_version(store):
    r = cli("datasets", "filter", "roll@v1", "--where", "length > 150", "--store", store.root,
            crash="store:before-manifest")
    assert r.returncode == -9 and store.versions("roll-filtered") == []
    r = cli("datasets", "filter", "roll@v1", "--where", "length > 150", "--store", store.root)
    assert r.returncode == 0 and r.stdout.strip() == "roll-filtered@v1"
    assert validate(store, "roll-filtered@v1") == [] and store.versions("roll") == [1]


def test_commands_refuse_bad_input_in_one_line(store):
    for args in (("filter", "roll@v1", "--where", "speed > 3"),
                 ("split", "roll@v1", "--fractions", "0.9,0.3"),
                 ("merge", "roll@v1", "nope@v1", "--as", "x"), ("compact", "roll@v1", "--target-mb", "0"),
                 ("filter", "roll@v1", "--where", "collision", "--as", "../up")):
        r = cli("datasets", *args, "--store", store.root)
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2 and len(lines) == 1 and "error" in lines[0], (args, r.stderr)
    assert store.names() == ["other", "roll"] and store.versions("roll") == [1]


def test_show_of_a_merge_names_every_source_and_only_what_holds_for_the_whole_version(store):
    filtered = filter_version(store, "other@v1", "not collision", as_name="calm")
    merged = merge_versions(store, ["roll@v1", filtered], "both")
    r = cli("datasets", "show", merged, "--store", str(store.root))
    assert r.returncode == 0, r.stderr
    lineage = next(line for line in r.stdout.splitlines() if line.startswith("  lineage"))
    assert lineage == f"  lineage  {merged} <- (roll@v1; {filtered} <- other@v1)"
    assert "seed mixed" in r.stdout and "seed 3" not in r.stdout            # roll's seed is not the merge's
    assert "  parents" not in r.stdout and f"made by  datasets merge of roll@v1, {filtered}" in r.stdout
    r = cli("datasets", "show", "roll@v1", "--store", str(store.root))
    assert "seed 3" in r.stdout and "mixed" not in r.stdout
