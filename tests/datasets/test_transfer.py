"""datasets push / pull between local and S3 stores (a real server on 127.0.0.1), and gc."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from safelane.datasets.errors import StoreError
from safelane.datasets.store import DatasetStore
from safelane.datasets.transfer import collect_garbage, copy_version, parse_duration
from safelane.datasets.validate import validate
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect

from ..conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[2]


def chain(store, versions=2):
    """roll@v1 and children, each with its own data file."""
    parent = None
    for i in range(versions):
        cfg = CollectConfig("roll", episodes=3, policy="rule", num_envs=3, seed=10 * i, parent=parent)
        parent = collect(cfg, store, progress=False)
    return parent


def test_push_to_s3_and_pull_back_give_the_same_versions(bucket, tmp_path):
    local, back = DatasetStore(tmp_path / "a"), DatasetStore(tmp_path / "b")
    remote = DatasetStore(f"{bucket}/d")
    top = chain(local)
    r = cli("datasets", "push", "roll", "--to", f"{bucket}/d", "--store", str(tmp_path / "a"), "--json")
    assert r.returncode == 0, r.stderr
    done = json.loads(r.stdout)
    assert done["copied"] == ["roll@v1", "roll@v2"]
    assert done["files_copied"] == 2 and done["files_present"] == 1       # v2 names v1's file too
    r = cli("datasets", "pull", "roll@v2", "--from", f"{bucket}/d", "--store", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr
    for store in (remote, back):
        assert validate(store, top) == [] and store.manifest(top).to_json() == local.manifest(top).to_json()
    np.testing.assert_array_equal(back.read_arrays(top, ("state",))["state"],
                                  local.read_arrays(top, ("state",))["state"])
    again = copy_version(local, remote, top)
    assert again.copied == [] and again.present == ["roll@v1", "roll@v2"] and again.files_copied == 0


COPY = """
import sys
from safelane.datasets.store import DatasetStore
from safelane.datasets.transfer import copy_version
print(copy_version(DatasetStore(sys.argv[1]), DatasetStore(sys.argv[2]), sys.argv[3]))
"""


@pytest.mark.parametrize("to_s3", [False, True])
def test_a_push_killed_midway_resumes_copying_only_what_is_missing(bucket, tmp_path, to_s3):
    src = DatasetStore(tmp_path / "a")
    top = chain(src, versions=3)
    dst_root = f"{bucket}/d" if to_s3 else str(tmp_path / "b")
    env = dict(os.environ, SAFELANE_CRASH_AT="store:copied-file:2")
    r = subprocess.run([sys.executable, "-c", COPY, str(tmp_path / "a"), dst_root, top], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == -9, r.stderr
    dst = DatasetStore(dst_root)
    assert dst.versions("roll") == [1]                 # v1 committed; v2's file arrived, its manifest not
    done = copy_version(src, dst, top)
    assert done.present == ["roll@v1"] and done.copied == ["roll@v2", "roll@v3"]
    # v1's file 1 is verified where it is (a version the destination holds is checked too), v2 names
    # files 1-2 (both there: v2's own arrived before the kill), v3 names 1-3: only 3 is sent
    assert done.files_copied == 1 and done.files_present == 1 + 2 + 2
    assert validate(dst, top) == []


def test_a_conflicting_destination_is_refused_before_anything_is_written(tmp_path):
    src, dst = DatasetStore(tmp_path / "a"), DatasetStore(tmp_path / "b")
    top = chain(src)
    collect(CollectConfig("roll", episodes=2, policy="rule", num_envs=2, seed=99), dst, progress=False)
    before = sorted(p.name for p in (tmp_path / "b").rglob("*"))
    r = cli("datasets", "push", top, "--to", str(tmp_path / "b"), "--store", str(tmp_path / "a"))
    assert r.returncode == 2 and "roll@v1 exists" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in (tmp_path / "b").rglob("*")) == before


def test_a_corrupted_source_file_is_not_copied(tmp_path):
    src, dst = DatasetStore(tmp_path / "a"), DatasetStore(tmp_path / "b")
    top = chain(src, versions=1)
    path = Path(src.local_files(top)[0])
    data = bytearray(path.read_bytes())
    data[100] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(StoreError, match="does not validate .*sha256"):
        copy_version(src, dst, top)
    assert dst.versions("roll") == []


def test_gc_removes_only_old_unreferenced_files(tmp_path):
    store = DatasetStore(tmp_path)
    chain(store, versions=1)
    env = dict(os.environ, SAFELANE_CRASH_AT="store:before-manifest")
    code = "from safelane.datasets.store import DatasetStore; " \
           "from safelane.training.stages.collection import collect; " \
           "from safelane.training.runtime.configs import CollectConfig; " \
           "collect(CollectConfig('roll', episodes=2, policy='rule', num_envs=2, seed=5), " \
           f"DatasetStore({str(tmp_path)!r}), progress=False)"
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, timeout=300).returncode == -9
    files = sorted((tmp_path / "roll" / "files").iterdir())
    indexes = sorted((tmp_path / "roll" / "index").iterdir())
    assert len(files) == 2 and len(indexes) == 2 and store.versions("roll") == [1]
    kept = collect_garbage(store, parse_duration("1h"))   # a data file and its index each
    assert kept.removed == [] and kept.kept_young == 2 and kept.referenced == 2
    entry = store.manifest("roll@v1").files[0]
    orphans = [next(p for p in files if f"files/{p.name}" != entry.path),
               next(p for p in indexes if p.stem != entry.index_sha256)]
    old = time.time() - 7200
    for orphan in orphans:
        os.utime(orphan, (old, old))
    dry = collect_garbage(store, parse_duration("1h"), dry_run=True)
    assert sorted(dry.removed) == sorted(map(str, orphans)) and all(p.exists() for p in orphans)
    r = cli("datasets", "gc", "--older-than", "1h", "--store", str(tmp_path))
    assert r.returncode == 0 and "removed 2" in r.stdout and not any(p.exists() for p in orphans)
    assert validate(store, "roll@v1") == [] and store.episodes("roll@v1").num_rows == 3


def test_a_reused_file_counts_as_new_for_gc(tmp_path):
    store = DatasetStore(tmp_path)
    top = chain(store, versions=1)
    path = Path(store.local_files(top)[0])
    os.utime(path, (0, 0))
    entry = store.manifest(top).files[0]
    store.put_file("roll", entry, path.read_bytes())
    assert time.time() - store.modified_at(str(path)) < 60


def test_gc_on_s3_and_an_unreadable_manifest(bucket, s3_server):
    import boto3

    store = DatasetStore(f"{bucket}/d")
    chain(store, versions=1)
    entry = store.manifest("roll@v1").files[0]
    orphan = entry.__class__(f"files/{'0' * 64}.parquet", "0" * 64, 1, 1, 1)
    client, name = boto3.client("s3", endpoint_url=s3_server), bucket.removeprefix("s3://")
    client.put_object(Bucket=name, Key=f"d/roll/files/{orphan.sha256}.parquet", Body=b"x")
    assert collect_garbage(store, 3600.0).kept_young == 1
    gone = collect_garbage(store, 0.0)
    assert gone.removed == [f"{name}/d/roll/files/{orphan.sha256}.parquet"]
    assert gone.referenced == 2  # a data file and its index
    client.put_object(Bucket=name, Key="d/roll/manifests/v2.json", Body=b"{not json")
    r = cli("datasets", "gc", "--older-than", "0s", "--store", f"{bucket}/d")
    assert r.returncode == 1 and "skipped roll" in r.stdout
    assert validate(store, "roll@v1") == []


@pytest.mark.parametrize("text", ["2x", "", "h", "-1h"])
def test_bad_grace_periods_are_one_line_errors(tmp_path, text):
    r = cli("datasets", "gc", "--older-than", text, "--store", str(tmp_path))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
