"""The episode index: written at publish, verified on read, computed for older files, copied, filtered."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from safelane.core.errors import ConfigError
from safelane.datasets.episodes import VERSION_SCHEMA
from safelane.datasets.errors import StoreError
from safelane.datasets.store import DatasetStore
from safelane.datasets.transfer import copy_version
from safelane.datasets.validate import validate
from safelane.datasets.where import episode_mask
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect


@pytest.fixture(scope="module")
def two_files(tmp_path_factory) -> Path:
    """roll@v1 (20 episodes) and roll@v2 extending it (6 more, a second file)."""
    root = tmp_path_factory.mktemp("episodes")
    store = DatasetStore(root)
    v1 = collect(CollectConfig("roll", episodes=20, policy="rule", num_envs=5, seed=1), store, progress=False)
    collect(CollectConfig("roll", episodes=6, policy="rule", num_envs=3, seed=50, parent=v1), store,
            progress=False)
    return root


def copy_of(root: Path, tmp_path: Path) -> DatasetStore:
    shutil.copytree(root, tmp_path / "s")
    return DatasetStore(tmp_path / "s")


def by_episode(store, ident):
    frame = store.read_pandas(ident)
    return frame.groupby("episode_id").agg(length=("step", "size"), ret=("reward", "sum"),
                                          collision=("collision", "any"), overrides=("override", "sum"),
                                          seed=("seed", "first"), n_traffic=("n_traffic", "first"))


def test_the_index_is_what_the_rows_say(two_files):
    store = DatasetStore(two_files)
    index = store.episodes("roll@v2")
    assert index.schema == VERSION_SCHEMA and index.num_rows == store.manifest("roll@v2").episodes == 26
    want = by_episode(store, "roll@v2")
    got = index.to_pandas().set_index("episode_id").loc[want.index]
    assert (got["length"].to_numpy() == want["length"].to_numpy()).all()
    assert np.allclose(got["return"], want["ret"], rtol=1e-6)
    assert (got["collision"].to_numpy() == want["collision"].to_numpy()).all()
    for name in ("overrides", "seed", "n_traffic"):
        assert (got[name].to_numpy() == want[name].to_numpy()).all(), name
    assert sorted(set(index.column("file").to_pylist())) == [0, 1]
    for f in (0, 1):  # each file's episodes tile its rows
        part = index.filter(pa.compute.equal(index.column("file"), f)).to_pandas()
        assert (part["row_start"].to_numpy() == np.r_[0, np.cumsum(part["length"])[:-1]]).all()


def test_files_published_before_the_index_get_it_computed(two_files, tmp_path):
    store = copy_of(two_files, tmp_path)
    want = store.episodes("roll@v2")
    for path in (tmp_path / "s" / "roll" / "manifests").glob("v*.json"):
        m = json.loads(path.read_text())
        for f in m["files"]:
            del f["index_sha256"]
        path.write_text(json.dumps(m))
    shutil.rmtree(tmp_path / "s" / "roll" / "index")
    assert store.episodes("roll@v2").equals(want)
    assert validate(store, "roll@v2") == []


def test_a_tampered_index_is_refused_and_reported(two_files, tmp_path):
    store = copy_of(two_files, tmp_path)
    entry = store.manifest("roll@v1").files[0]
    path = Path(store.index_path("roll", entry))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(StoreError, match="episode index of .* does not match its sha256"):
        store.episodes("roll@v2")
    assert any("episode index" in p for p in validate(store, "roll@v2"))


def test_an_index_rewritten_with_its_hash_still_has_to_match_the_rows(two_files, tmp_path):
    import hashlib

    store = copy_of(two_files, tmp_path)
    entry = store.manifest("roll@v1").files[0]
    index = pq.read_table(store.index_path("roll", entry))
    lied = index.set_column(index.schema.get_field_index("collision"), index.schema.field("collision"),
                            pa.array([not c for c in index.column("collision").to_pylist()]))
    sink = pa.BufferOutputStream()
    pq.write_table(lied, sink)
    data = sink.getvalue().to_pybytes()
    digest = hashlib.sha256(data).hexdigest()
    (tmp_path / "s" / "roll" / "index" / f"{digest}.parquet").write_bytes(data)
    for path in (tmp_path / "s" / "roll" / "manifests").glob("v*.json"):
        path.write_text(path.read_text().replace(entry.index_sha256, digest))
    assert f"{entry.path}: its episode index differs from its episodes" in validate(store, "roll@v1")


def test_reading_some_episodes_skips_files_that_hold_none(two_files, tmp_path):
    store = copy_of(two_files, tmp_path)
    first, second = store.manifest("roll@v2").files
    wanted = store.episodes("roll@v2").filter(pa.compute.equal(pa.compute.field("file"), 1)) \
        .column("episode_id").to_pylist()[:2]
    Path(store.file_path("roll", first)).write_bytes(b"gone")   # never read for these episodes
    table = store.read_table("roll@v2", episodes=wanted)
    assert sorted(set(table.column("episode_id").to_pylist())) == sorted(wanted)
    with pytest.raises(StoreError, match="does not match its sha256"):
        store.read_table("roll@v2", episodes=[0])


def test_copies_carry_the_index(two_files, tmp_path):
    src, dst = DatasetStore(two_files), DatasetStore(tmp_path / "dst")
    copy_version(src, dst, "roll@v2")
    assert validate(dst, "roll@v2") == [] and dst.episodes("roll@v2").equals(src.episodes("roll@v2"))
    assert len(list((tmp_path / "dst" / "roll" / "index").iterdir())) == 2


def test_where_expressions(two_files):
    index = DatasetStore(two_files).episodes("roll@v2")
    frame = index.to_pandas()
    mask = episode_mask(index, "not collision and n_traffic in 10..20 and return > -60")
    want = (~frame["collision"]) & frame["n_traffic"].between(10, 20) & (frame["return"] > -60)
    assert (mask == want.to_numpy()).all() and 0 < mask.sum() < len(frame)
    assert (episode_mask(index, "seed >= 50") == (frame["seed"] >= 50).to_numpy()).all()
    assert (episode_mask(index, "collision == false") == ~frame["collision"].to_numpy()).all()
    for bad, message in [("speed > 3", "unknown column 'speed'"), ("return", "is a number"),
                         ("collision > 1", "is true or false"), ("return >> 3", "cannot read"),
                         ("", "empty"), ("collision and", "cannot read 'collision and'")]:
        with pytest.raises(ConfigError, match=message):
            episode_mask(index, bad)
