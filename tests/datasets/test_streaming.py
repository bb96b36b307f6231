"""Windows streamed from row groups: the same windows, splits and epochs as in memory, in a bounded cache."""

import numpy as np
import pytest

from safelane.core.definitions import STATE_DIM
from safelane.datasets import parquet_io
from safelane.datasets.errors import StoreError
from safelane.datasets.store import DatasetStore
from safelane.datasets.streaming import StreamingWindows
from safelane.datasets.windows import SequenceWindows
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect


@pytest.fixture(scope="module")
def small_groups(tmp_path_factory):
    """roll@v1: 30 episodes in 2 files, row groups of about 600 rows (many per file)."""
    root = tmp_path_factory.mktemp("stream")
    patch = pytest.MonkeyPatch()
    patch.setattr(parquet_io, "ROW_GROUP_ROWS", 600)
    try:
        collect(CollectConfig("roll", episodes=30, policy="rule", num_envs=5, episodes_per_shard=15, seed=8),
                DatasetStore(root), progress=False)
    finally:
        patch.undo()
    return DatasetStore(root)


def in_memory(store, h, k):
    cols = store.read_arrays("roll@v1", ("episode_id", "state", "next_state", "action"))
    return SequenceWindows.build(cols["episode_id"], cols["state"], cols["next_state"], cols["action"], h, k)


def windows_as_rows(batch):
    """Each window as bytes, to compare sets of windows whatever their order."""
    return sorted(bytes(np.concatenate([s.ravel(), a.astype(np.float32), t.ravel()]).data)
                  for s, a, t in zip(batch.states, batch.actions, batch.targets, strict=True))


def test_the_stream_holds_the_windows_and_split_of_the_in_memory_path(small_groups):
    stream = StreamingWindows.open(small_groups, "roll@v1", 6, 3, cache_mb=1)
    assert len(stream.groups) >= 8
    whole = in_memory(small_groups, 6, 3)
    assert len(stream) == len(whole)
    streamed = stream.materialize(np.unique(whole.window_episode))
    assert np.array_equal(streamed.window_episode, whole.window_episode)
    for a, b in zip(streamed.get(np.arange(len(whole))), whole.get(np.arange(len(whole))), strict=True):
        assert np.array_equal(a, b)
    some = np.unique(whole.window_episode)[::3]               # a few episodes of many row groups
    part = stream.materialize(some)
    index = small_groups.episodes("roll@v1").to_pandas().set_index("episode_id")
    assert len(part.states) == int((index.loc[some, "length"] + 1).sum())   # only their states kept
    want = whole.get(np.flatnonzero(np.isin(whole.window_episode, some)))
    for a, b in zip(part.get(np.arange(len(part))), want, strict=True):
        assert np.array_equal(a, b)
    episodes = stream.split((0.6, 0.2, 0.2), seed=3)
    windows = whole.split((0.6, 0.2, 0.2), seed=3)
    for eps, idx in zip(episodes, windows, strict=True):
        assert np.array_equal(eps, np.unique(whole.window_episode[idx]))


def test_an_epoch_serves_every_window_once_shuffled_and_seeded(small_groups):
    stream = StreamingWindows.open(small_groups, "roll@v1", 6, 3, cache_mb=0.4)
    train = stream.split(seed=1)[0]
    batches = stream.batches(train, 128, shuffle=True, seed=5)
    first = list(batches)
    assert len(first) == len(batches) and all(len(b.states) == 128 for b in first[:-1])
    whole = in_memory(small_groups, 6, 3)
    want = whole.get(np.flatnonzero(np.isin(whole.window_episode, train)))
    got = [np.concatenate(x) for x in zip(*first, strict=True)]
    assert windows_as_rows(type(want)(*got)) == windows_as_rows(want)
    second = list(batches)                                   # a new order on the next pass
    assert not np.array_equal(first[0].states, second[0].states)
    again = list(stream.batches(train, 128, shuffle=True, seed=5))
    assert all(np.array_equal(a.states, b.states) for a, b in zip(first, again, strict=True))
    assert stream.peak_cache_bytes <= 0.4e6 + max(b.nbytes for b in stream._cache.values())


def test_a_tampered_file_is_refused_when_opened(small_groups, tmp_path):
    import shutil
    from pathlib import Path

    shutil.copytree(small_groups.root, tmp_path / "s")
    store = DatasetStore(tmp_path / "s")
    path = Path(store.local_files("roll@v1")[1])
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(StoreError, match="does not match its sha256"):
        StreamingWindows.open(store, "roll@v1", 6, 3, cache_mb=1)


@pytest.fixture(scope="module")
def growing(tmp_path_factory):
    """big@v1 (60 episodes) and big@v2 = 3x as many (180), row groups of about 600 rows."""
    root = tmp_path_factory.mktemp("growing")
    store = DatasetStore(root)
    patch = pytest.MonkeyPatch()
    patch.setattr(parquet_io, "ROW_GROUP_ROWS", 600)
    try:
        shards = {"policy": "rule", "num_envs": 30, "episodes_per_shard": 30}
        v1 = collect(CollectConfig("big", episodes=60, seed=1, **shards), store, progress=False)
        collect(CollectConfig("big", episodes=120, seed=900, parent=v1, **shards), store, progress=False)
    finally:
        patch.undo()
    return store


def traced_peak(run) -> int:
    """Peak bytes numpy and Python allocated while ``run()`` ran (tracemalloc sees numpy's buffers).

    Arrow's buffers are not traced: streamed, they are one row group's, decoded and dropped; the peak
    RSS of both paths at 1 M and 20 M transitions is in benchmarks/RESULTS.md (bench_windows.py).
    """
    import tracemalloc

    tracemalloc.start()
    try:
        run()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_peak_memory_of_a_streamed_pass_does_not_grow_with_the_version(growing):
    from safelane.predictor.data import load_windows
    from safelane.predictor.streamed_fit import open_stream, scored_sample, should_stream

    cap_mb = 4.0

    def epoch_and_report(version):
        def run():
            stream = open_stream(growing, version, 10, 5, cap_mb)
            train, _, test = stream.split(seed=0)
            served = sum(len(b.states) for b in stream.batches(train, 512, True, 0))
            assert served == stream.count(train)
            stream.materialize(scored_sample(stream, test, cap_mb, 0).episodes)
        return run

    rows = growing.manifest("big@v2").rows
    assert should_stream(growing, "big@v2", cap_mb) and rows >= 3 * growing.manifest("big@v1").rows * 0.9
    assert rows * 2 * STATE_DIM * 4 > cap_mb * 1e6      # its states alone do not fit the cap
    small, large = traced_peak(epoch_and_report("big@v1")), traced_peak(epoch_and_report("big@v2"))
    assert large < cap_mb * 1e6 and large < 1.25 * small + 0.5e6, (small, large)
    in_memory = traced_peak(lambda: load_windows(growing, "big@v2", 10, 5))
    assert in_memory > large, (in_memory, large)         # even counting numpy's share of it only


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_fit_and_report_run_streamed_under_the_cap(growing, tmp_path):
    import json

    from ..faults.conftest import cli

    args = ["--store", growing.root, "--history", "6", "--horizon", "3", "--hidden", "8", "--max-epochs", "1"]
    r = cli("fit-rnn", "--dataset", "big@v2", "--run-dir", tmp_path / "fit", "--memory-mb", "4", *args[:2],
            *args[2:], "--no-progress")
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "fit" / "report.json").read_text())
    assert report["split"].startswith("test: a seeded sample of") and report["streamed"]["memory_mb"] == 4
    assert report["streamed"]["peak_cache_mb"] <= 1.0 + 0.2          # a quarter of the cap, one group over
    r = cli("predictor-report", "--predictor", tmp_path / "fit" / "predictor.safetensors", "--dataset",
            "big@v1", "--store", growing.root, "--memory-mb", "4", "--out", tmp_path / "rep", "--json")
    assert r.returncode == 0, r.stderr
    assert "streamed from row groups" in json.loads(r.stdout)["split"]
    r = cli("fit-rnn", "--dataset", "big@v2", "--run-dir", tmp_path / "x", "--memory-mb", "4", "--strategy",
            "ddp", "--devices", "2", *args[:2], "--no-progress")
    assert r.returncode == 2 and "does not support strategy ddp" in r.stderr


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_a_streamed_report_scoring_every_window_equals_the_in_memory_one(growing, tmp_path, monkeypatch):
    from safelane.predictor import streamed_fit
    from safelane.predictor.scoring import predictor_report
    from safelane.training.runtime.configs import FitConfig
    from safelane.training.stages.fitting import fit_rnn

    fit_rnn(FitConfig("big@v1", history=6, horizon=3, hidden=8, max_epochs=1), growing, tmp_path / "fit",
            progress=False)
    artifact = tmp_path / "fit" / "predictor.safetensors"
    memory, _ = predictor_report(artifact, growing, "big@v1", tmp_path / "a")
    monkeypatch.setattr(streamed_fit, "IN_MEMORY_BYTES_PER_ROW", 10**6)   # every version "too large"
    streamed, _ = predictor_report(artifact, growing, "big@v1", tmp_path / "b", memory_mb=2000)
    assert streamed["split"].startswith("test (the version it was trained on): all ")
    assert streamed["windows"] == memory["windows"] and streamed["summary"] == memory["summary"]
