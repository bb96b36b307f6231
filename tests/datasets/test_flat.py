"""The ``flat`` export: one plain Parquet file holding the version's rows as the store reads them."""

import json

import pyarrow.parquet as pq
import pytest

from safelane.datasets.store import DatasetStore

from ..conftest import publish, run_cli


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = DatasetStore(tmp_path_factory.mktemp("flat") / "store")
    publish(store, "roll", episodes=4, seed=3)
    return store


def test_the_file_holds_the_version_s_rows_schema_and_provenance(store, tmp_path):
    out = tmp_path / "roll.parquet"
    r = run_cli("datasets", "export", "roll", "--format", "flat", "--out", out, "--store", store.root,
                "--json")
    assert r.returncode == 0, r.stderr
    done = json.loads(r.stdout)
    assert done == {"format": "flat", "dataset_id": "roll@v1", "rows": store.read_table("roll").num_rows,
                    "out": str(out)}
    table = pq.read_table(out)
    stored = store.read_table("roll")
    assert table.equals(stored.replace_schema_metadata(table.schema.metadata))
    key = b"safelane.schema_version"
    assert table.schema.metadata[key] == stored.schema.metadata[key]
    meta = table.schema.metadata
    assert meta[b"safelane.dataset_id"] == b"roll@v1"
    assert json.loads(meta[b"safelane.provenance"]) == json.loads(json.dumps(
        store.manifest("roll").provenance, default=str))


def test_some_episodes_only_and_the_sentence_after(store, tmp_path):
    out = tmp_path / "some.parquet"
    r = run_cli("datasets", "export", "roll@v1", "--format", "flat", "--episodes", "1,3", "--out", out,
                "--store", store.root)
    assert r.returncode == 0, r.stderr
    assert sorted(set(pq.read_table(out).column("episode_id").to_pylist())) == [1, 3]
    assert r.stdout.strip() == f"wrote {pq.read_metadata(out).num_rows} rows of roll@v1 to {out}"


def test_a_directory_as_out_is_one_line_and_leaves_nothing(store, tmp_path):
    r = run_cli("datasets", "export", "roll", "--format", "flat", "--out", tmp_path, "--store", store.root)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert list(tmp_path.iterdir()) == []
