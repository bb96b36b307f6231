"""Datasets on an S3-compatible object store, against a real server on 127.0.0.1 (moto's server
mode; pyarrow's S3 client speaks HTTP to it): publish, read with pyarrow, polars and DuckDB, concurrent
publishers on one version, a kill before the commit, corruption and bad stores."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from safelane.datasets.errors import StoreError
from safelane.datasets.store import DatasetStore
from safelane.datasets.validate import validate
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect

from ..conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[2]


def rule_collect(store, episodes=6, **kw):
    return collect(CollectConfig("roll", episodes=episodes, policy="rule", num_envs=3, **kw), store,
                   progress=False)


def test_a_version_on_s3_is_the_version_on_disk(bucket, tmp_path):
    remote, local = DatasetStore(f"{bucket}/team/data"), DatasetStore(tmp_path)
    v = rule_collect(remote)
    assert v == rule_collect(local) == "roll@v1"
    assert [f.sha256 for f in remote.manifest(v).files] == [f.sha256 for f in local.manifest(v).files]
    a, b = remote.read_arrays(v, ("state", "action")), local.read_arrays(v, ("state", "action"))
    np.testing.assert_array_equal(a["state"], b["state"])
    assert validate(remote, v) == []
    assert rule_collect(remote, parent=v, seed=7) == "roll@v2"
    assert remote.lineage("roll") == ["roll@v2", "roll@v1"]
    r = cli("datasets", "list", "--store", f"{bucket}/team/data")
    assert r.returncode == 0 and "roll@v2" in r.stdout
    assert all(f.startswith(f"{bucket}/team/data/roll/files/") for f in remote.files(v))


def test_readers_open_the_published_files_directly(bucket, s3_server):
    import duckdb
    import polars as pl
    import pyarrow.dataset as ds

    store = DatasetStore(f"{bucket}/data")
    v = rule_collect(store)
    rows = store.manifest(v).rows
    uris = store.files(v)
    arrow_files = ds.dataset([u.removeprefix("s3://") for u in uris], filesystem=store.fs, format="parquet")
    assert arrow_files.count_rows() == rows
    frame = pl.scan_parquet(uris, storage_options={
        "aws_endpoint_url": s3_server, "aws_access_key_id": "testing", "aws_secret_access_key": "testing",
        "aws_region": "us-east-1", "aws_allow_http": "true"}).select(pl.len()).collect()
    assert frame.item() == rows
    # DuckDB's own S3 reader (httpfs) is an extension it downloads; over the pyarrow dataset it needs none
    assert duckdb.sql("SELECT count(*) FROM arrow_files").fetchall()[0][0] == rows


PUBLISHER = """
import sys
from safelane.datasets.store import DatasetStore
from safelane.training.stages.collection import collect
from safelane.training.runtime.configs import CollectConfig
store = DatasetStore(sys.argv[1])
for i in range(int(sys.argv[3])):
    print(collect(CollectConfig("shared", episodes=2, policy="rule", num_envs=2, seed=int(sys.argv[2]) + i),
                  store, progress=False), flush=True)
"""


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_concurrent_publishers_never_share_a_version(bucket):
    root = f"{bucket}/data"
    procs = [subprocess.Popen([sys.executable, "-c", PUBLISHER, root, str(1000 * w), "3"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for w in range(3)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    claimed = [line for out, _ in outs for line in out.split()]
    store = DatasetStore(root)
    assert sorted(claimed) == sorted(f"shared@v{n}" for n in range(1, 10)) == \
        sorted(f"shared@v{n}" for n in store.versions("shared"))
    seeds = sorted(store.manifest(v).provenance["seed"] for v in claimed)
    assert seeds == sorted(1000 * w + i for w in range(3) for i in range(3))     # nothing overwritten


def test_a_publisher_killed_before_its_commit_leaves_no_version(bucket):
    root = f"{bucket}/data"
    env = dict(os.environ, SAFELANE_CRASH_AT="store:before-manifest")
    r = subprocess.run([sys.executable, "-c", PUBLISHER, root, "0", "1"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == -9
    store = DatasetStore(root)
    assert store.versions("shared") == []                     # only an unreferenced data file remains
    assert rule_collect(store) == "roll@v1"


def test_validate_finds_a_corrupted_object(bucket, s3_server):
    import boto3

    store = DatasetStore(f"{bucket}/data")
    v = rule_collect(store)
    key = store.local_files(v)[0].split("/", 1)[1]
    client = boto3.client("s3", endpoint_url=s3_server)
    body = bytearray(client.get_object(Bucket=bucket[5:], Key=key)["Body"].read())
    body[len(body) // 2] ^= 0xFF
    client.put_object(Bucket=bucket[5:], Key=key, Body=bytes(body))
    problems = validate(store, v)
    assert problems and "sha256" in problems[0]
    r = cli("datasets", "validate", v, "--store", f"{bucket}/data")
    assert r.returncode == 1 and "sha256" in r.stdout + r.stderr


@pytest.mark.parametrize(("store", "message"), [
    ("s3://no-such-bucket-here/data", "does not exist"),
    ("gs://bucket/data", "unsupported store URI scheme 'gs'"),
    ("s3:///data", "needs a bucket"),
    ("s3://b/data?region=x", "unknown option 'region'"),
])
def test_bad_stores_are_one_line_errors(s3_server, store, message):
    r = cli("collect", "--policy", "rule", "--episodes", "2", "--dataset", "roll", "--store", store)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_an_unreachable_endpoint_fails_fast_with_one_line(s3_server, monkeypatch):
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    with pytest.raises(StoreError, match="store s3://b/data"):
        DatasetStore("s3://b/data")
    r = cli("datasets", "list", "--store", "s3://b/data")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_the_endpoint_can_be_given_in_the_uri(bucket, s3_server, monkeypatch):
    monkeypatch.delenv("AWS_ENDPOINT_URL")
    host = s3_server.removeprefix("http://")
    store = DatasetStore(f"{bucket}/data?endpoint_override={host}&scheme=http")
    assert rule_collect(store) == "roll@v1" and json.loads(store.manifest("roll").to_json())["rows"] > 0


def test_the_docs_snippet_runs(bucket, s3_server):
    text = (ROOT / "docs" / "scale.md").read_text()
    snippet = text.split("```python\n", 1)[1].split("```", 1)[0]
    store = DatasetStore(f"{bucket}/safelane")
    collect(CollectConfig("rollouts", episodes=4, policy="rule", num_envs=2), store, progress=False)
    scope: dict = {}
    exec(snippet.replace("s3://team/safelane", f"{bucket}/safelane"), scope)   # noqa: S102 - our own docs
    assert scope["arrow_files"].count_rows() == store.manifest("rollouts@v1").rows


def test_wrong_credentials_are_one_line_and_write_nothing(tmp_path):
    """A server that checks signatures (moto with authentication on, its own process) refuses unknown keys."""
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              env={**os.environ, "INITIAL_NO_AUTH_ACTION_COUNT": "0"},
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(200):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        env = {**os.environ, "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "AKIAWRONG",
               "AWS_SECRET_ACCESS_KEY": "wrong", "AWS_DEFAULT_REGION": "us-east-1"}
        r = subprocess.run([sys.executable, "cli.py", "collect", "--policy", "rule", "--episodes", "2",
                            "--dataset", "roll", "--store", "s3://team/data"], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "s3://team/data" in r.stderr, r.stderr
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_derived_versions_cards_and_streamed_windows_on_s3(bucket):
    from safelane.datasets.lifecycle import filter_version, merge_versions, split_version
    from safelane.datasets.streaming import StreamingWindows
    from safelane.datasets.windows import SequenceWindows

    store = DatasetStore(f"{bucket}/d")
    v = rule_collect(store, episodes=8)
    assert store.episodes(v).num_rows == 8
    kept = filter_version(store, v, "length > 0")                     # every episode: the file shared
    assert store.manifest(kept).files == store.manifest(v).files
    train, test = split_version(store, v, (0.5, 0.5), seed=1)
    merged = merge_versions(store, [train, kept], "both")               # kept's files copied server-side
    for version in (kept, train, test, merged):
        assert validate(store, version) == [], version
    assert store.manifest(merged).episodes == 4 + 8
    card = store.fs.open_input_file(f"{store.root}/roll-filtered/README-v1.md").read().decode()
    assert card.startswith("# roll-filtered@v1")
    stream = StreamingWindows.open(store, v, 4, 2, cache_mb=1)
    cols = store.read_arrays(v, ("episode_id", "state", "next_state", "action"))
    whole = SequenceWindows.build(cols["episode_id"], cols["state"], cols["next_state"], cols["action"], 4, 2)
    got = stream.materialize(np.unique(whole.window_episode)).get(np.arange(len(whole)))
    for a, b in zip(got, whole.get(np.arange(len(whole))), strict=True):
        np.testing.assert_array_equal(a, b)
