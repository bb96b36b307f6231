"""What validate, list, show and import refuse or report: the integrity promises of issue 11."""

import json
from pathlib import Path

import numpy as np
import pytest

from safelane.datasets.errors import StoreError
from safelane.datasets.ids import DatasetIdError, check_name
from safelane.datasets.mcap_versions import import_mcap_version
from safelane.datasets.store import DatasetStore
from safelane.datasets.validate import validate
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect


def rule_collect(store, name="r", episodes=4, **kw):
    return collect(CollectConfig(name, episodes=episodes, policy="rule", num_envs=4, **kw), store,
                   progress=False)


@pytest.fixture
def store(tmp_path):
    s = DatasetStore(tmp_path / "store")
    rule_collect(s)
    rule_collect(s, parent="r@v1", seed=50)
    return s


def manifest_path(store, version):
    return Path(store.root) / "r" / "manifests" / f"v{version}.json"


def edit_manifest(store, version, change):
    path = manifest_path(store, version)
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize("change, message", [
    (lambda m: m.update(episodes=99), "total episodes"),
    (lambda m: m["files"][0].update(episodes=3), "episodes, manifest says 3"),
    (lambda m: m.update(id="r@v1"), "does not match its file name"),
    (lambda m: m.update(parents=["r@v9"]), "not an older version"),
    (lambda m: m.update(parents=["other@v1"]), "another dataset"),
    (lambda m: m.update(parents=["r@v2"]), "not an older version"),
    (lambda m: m.update(statistics={}), "statistics lack"),
    (lambda m: m["files"].reverse(), "not the first files"),
])
def test_validate_reports_what_the_manifest_gets_wrong(store, change, message):
    assert validate(store, "r@v2") == []
    edit_manifest(store, 2, change)
    problems = validate(store, "r@v2")
    assert any(message in p for p in problems), problems


def test_a_missing_parent_is_reported(store):
    manifest_path(store, 1).unlink()
    assert any("missing or unreadable" in p for p in validate(store, "r@v2"))


def test_a_data_file_renamed_to_another_hash_is_reported(store):
    m = store.manifest("r@v1")
    old = Path(store.root) / "r" / m.files[0].path
    fake = "0" * 64
    old.rename(old.with_name(f"{fake}.parquet"))
    edit_manifest(store, 1, lambda d: d["files"][0].update(path=f"files/{fake}.parquet"))
    assert any("does not match its recorded sha256" in p for p in validate(store, "r@v1"))


def test_show_terminates_on_a_self_referential_parent(store):
    edit_manifest(store, 2, lambda m: m.update(parents=["r@v2"]))
    assert store.lineage("r@v2") == ["r@v2"]


def test_list_reports_an_unreadable_manifest_and_lists_the_rest(store, capsys):
    from safelane.cli import main

    manifest_path(store, 1).write_bytes(b"\xff\xfe garbage")
    assert main(["datasets", "list", "--store", store.root]) == 1
    out, err = capsys.readouterr()
    assert "r@v2" in out and "r@v1" not in out
    assert len(err.strip().splitlines()) == 1 and "r@v1" in err


@pytest.mark.parametrize("bad", [b"[1, 2]", b'{"format_version": 1}', b"\x00\x01", b""])
def test_a_malformed_manifest_is_one_store_error(store, bad):
    manifest_path(store, 2).write_bytes(bad)
    with pytest.raises(StoreError):
        store.manifest("r@v2")
    assert validate(store, "r@v2")  # reported, not raised


def test_a_manifest_that_is_a_directory_is_one_store_error(store):
    manifest_path(store, 2).unlink()
    manifest_path(store, 2).mkdir()
    with pytest.raises(StoreError, match="not a file"):
        store.manifest("r@v2")


@pytest.mark.parametrize("name", ["r\n", "r\n\n", " r", "r "])
def test_names_with_whitespace_are_refused(name):
    with pytest.raises(DatasetIdError):
        check_name(name)


def test_the_parent_is_resolved_once_even_if_a_version_lands_meanwhile(store, monkeypatch):
    import safelane.training.stages.collection as collect_module

    real = collect_module.record_episodes

    def record_then_race(*args, **kwargs):  # another publisher lands while this one records
        episodes = real(*args, **kwargs)
        monkeypatch.setattr(collect_module, "record_episodes", real)
        rule_collect(store, seed=900)
        return episodes

    monkeypatch.setattr(collect_module, "record_episodes", record_then_race)
    child = rule_collect(store, parent="r", seed=70)  # "r" meant r@v2 when the collect started
    assert child == "r@v4" and store.manifest(child).parents == ["r@v2"]
    assert validate(store, child) == []


def test_a_publisher_that_loses_the_cleanup_race_carries_on(store, monkeypatch):
    tmp = Path(store.root) / "r" / "tmp"
    (tmp / "999999999-dead.parquet").write_bytes(b"x")

    class LosesTheRace:  # another publisher deletes each dead temporary just before this one does
        def __init__(self, fs):
            self.fs = fs

        def __getattr__(self, name):
            return getattr(self.fs, name)

        def delete_file(self, path):
            self.fs.delete_file(path)
            raise FileNotFoundError(path)

    store.fs = LosesTheRace(store.fs)
    assert rule_collect(store, seed=7) == "r@v3"
    assert not (tmp / "999999999-dead.parquet").exists()


def test_only_this_hosts_dead_temporaries_are_cleaned(store):
    """On a filesystem shared by several hosts, another host's process ids mean nothing here."""
    from safelane.datasets.intents import HOST_TAG

    tmp = Path(store.root) / "r" / "tmp"
    ours, theirs = tmp / f"999999999-{HOST_TAG}-ab12.parquet", tmp / "999999999-otherhost-ab12.parquet"
    ours.write_bytes(b"x")
    theirs.write_bytes(b"x")
    rule_collect(store, seed=8)
    assert not ours.exists() and theirs.exists()



def test_import_refuses_steps_out_of_order_and_interleaved_episodes(store, tmp_path):
    from safelane.datasets.mcap import export_mcap

    frame = store.read_pandas("r@v1")
    for name, broken in [("swapped", frame.iloc[np.r_[1, 0, 2:len(frame)]]),
                         ("interleaved", frame.iloc[np.r_[0:3, len(frame) - 2, 3:len(frame) - 2,
                                                          len(frame) - 1]])]:
        path = tmp_path / f"{name}.mcap"
        export_mcap(broken.reset_index(drop=True), path, "r@v1")
        with pytest.raises(StoreError, match="refusing to publish"):
            import_mcap_version(store, "imported", path)
    assert store.versions("imported") == []


def test_a_store_root_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(StoreError, match="not a directory"):
        DatasetStore(tmp_path / "f" / "deeper")


@pytest.mark.parametrize("column, edit, message", [
    ("collision_cause", lambda v, c: np.where(c, "none", v), "exactly on the rows"),
    ("collision_cause", lambda v, c: np.where(c, "hit_by_a_meteor", v), "not one of"),
    ("ego_responsible", lambda v, c: np.where(c, v, True), "without a collision"),
    ("collision_vehicle", lambda v, c: np.where(c, v, 3), "names a vehicle"),
    ("cost", lambda v, c: np.where(c, v, -1.0), "negative"),
])
def test_validate_checks_the_collision_attribution(store, column, edit, message):
    import pyarrow as pa

    from safelane.datasets.validate import attribution_problems

    table = store.read_table("r@v1")
    assert attribution_problems("f", table) == []
    collided = table.column("collision").to_numpy()
    values = np.asarray(table.column(column).to_pylist(), dtype=object)
    changed = pa.array(edit(values, collided).tolist(), type=table.schema.field(column).type)
    bad = table.set_column(table.schema.get_field_index(column), table.schema.field(column), changed)
    assert any(message in p for p in attribution_problems("f", bad))
