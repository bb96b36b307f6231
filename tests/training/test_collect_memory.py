"""``collect`` holds one shard at a time: its peak memory does not grow with the number of shards."""

import json
import subprocess
import sys

import numpy as np

from safelane.datasets.rollouts import statistics
from safelane.datasets.store import DatasetStore
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import STATS_COLUMNS, collect

SHARD = {"policy": "rule", "num_envs": 20, "episodes_per_shard": 20}


PEAKS = """
import json, sys
from safelane.datasets.store import DatasetStore
from safelane.tests.datasets.test_streaming import traced_peak
from safelane.training.stages.collection import collect
from safelane.training.runtime.configs import CollectConfig
shard, store = json.loads(sys.argv[1]), DatasetStore(sys.argv[2])
collect(CollectConfig("warm", episodes=20, seed=5, **shard), store, progress=False)  # compile, import
one = traced_peak(lambda: collect(CollectConfig("one", episodes=20, seed=1, **shard), store, progress=False))
eight = traced_peak(lambda: collect(CollectConfig("eight", episodes=160, seed=1, **shard), store,
                                    progress=False))
print(json.dumps([one, eight]))
"""


def test_peak_memory_is_one_shards_whatever_the_shards(tmp_path):
    # In a process of its own: tracemalloc counts every thread's allocations, and a test worker may hold
    # other tests' threads (the in-process S3 server answering an intent's renewal, Ray's clients).
    out = subprocess.run([sys.executable, "-c", PEAKS, json.dumps(SHARD), str(tmp_path / "store")],
                         capture_output=True, text=True, timeout=600, check=True)
    one, eight = json.loads(out.stdout.strip().splitlines()[-1])
    store = DatasetStore(tmp_path / "store")
    assert store.manifest("eight@v1").rows > 7 * store.manifest("one@v1").rows
    assert eight < 1.25 * one, (one, eight)  # holding every shard's statistics columns: about 2.4x


def test_merged_statistics_are_those_of_all_rows(tmp_path):
    store = DatasetStore(tmp_path / "store")
    v1 = collect(CollectConfig("r", episodes=40, seed=2, **SHARD), store, progress=False)
    v2 = collect(CollectConfig("r", episodes=60, seed=90, parent=v1, **SHARD), store, progress=False)
    merged = store.manifest(v2).statistics
    direct = statistics(store.read_arrays(v2, STATS_COLUMNS))
    for key in ("action_counts", "overrides", "collisions", "truncations", "collision_causes",
                "responsible_collisions"):
        assert merged[key] == direct[key], key
    for name, moments in direct["features"].items():
        for stat, value in moments.items():
            # shards are summarized before the float32 rounding of the stored values, as they always were
            assert np.isclose(merged["features"][name][stat], value, rtol=1e-6, atol=1e-6), (name, stat)
