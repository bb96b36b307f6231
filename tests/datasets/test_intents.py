"""Publishes in progress as gc sees them: intents, files set aside and put back, corrupt files replaced."""

import os
import time
from pathlib import Path

from safelane.datasets.intents import INTENT_DIR, INTENT_TTL_S, aside_name, is_live, owner, set_aside_origin
from safelane.datasets.store import DatasetStore
from safelane.datasets.transfer import collect_garbage
from safelane.datasets.validate import validate
from safelane.training.runtime.configs import CollectConfig
from safelane.training.stages.collection import collect


def make_old(root: Path) -> None:
    old = time.time() - 7200
    for p in root.rglob("*"):
        if p.is_file():
            os.utime(p, (old, old))


def test_owned_names_and_liveness():
    name = aside_name("files", "ab.parquet")
    pid, host = owner(name)
    assert pid == os.getpid() and host and set_aside_origin(name) == "files/ab.parquet"
    assert is_live(name, age_s=1e9, grace_s=1.0)                          # this process runs
    assert not is_live(name.replace(f"{os.getpid()}-", "999999999-", 1), age_s=0.0, grace_s=60.0)
    assert is_live("1-otherhost-abcd.json", age_s=10.0, grace_s=60.0)     # elsewhere: by its age
    assert not is_live("1-otherhost-abcd.json", age_s=INTENT_TTL_S + 1, grace_s=60.0)
    assert is_live("1-otherhost-abcd.json", age_s=INTENT_TTL_S - 1, grace_s=1.0)   # never below renewal
    assert is_live("1-otherhost-abcd.json", age_s=3000.0, grace_s=3600.0)
    assert set_aside_origin("1-h-x~manifests~v1.json") is None and owner("v1.json") == (None, None)


def test_gc_keeps_what_a_publish_in_progress_wrote_and_collects_it_once_abandoned(tmp_path):
    store = DatasetStore(tmp_path)
    collect(CollectConfig("roll", episodes=4, policy="rule", num_envs=2, seed=1), store, progress=False)
    table = store.read_table("roll@v1")
    entry = store.write_table("other", table, [0, table.num_rows])     # a publish not yet committed
    make_old(tmp_path)
    assert list((tmp_path / "other" / INTENT_DIR).iterdir())
    kept = collect_garbage(store, 60.0)
    assert kept.removed == [] and kept.kept_for_publish == 2 and kept.publishing
    store.end_publish("other")                                         # abandoned
    intent = tmp_path / "other" / INTENT_DIR / "999999999-otherhost-dead.json"
    intent.write_text("{}")
    os.utime(intent, (time.time() - 7200,) * 2)                       # stale: another host's, old
    dry = collect_garbage(store, 60.0, dry_run=True)
    assert len(dry.removed) == 2 and intent.exists()                  # a dry run removes nothing at all
    gone = collect_garbage(store, 60.0)
    assert not intent.exists()
    assert sorted(gone.removed) == sorted([store.file_path("other", entry), store.index_path("other", entry)])
    assert not list((tmp_path / "other" / "gc").iterdir()) and validate(store, "roll@v1") == []


def test_a_file_with_the_right_name_and_wrong_bytes_is_written_again(tmp_path):
    store = DatasetStore(tmp_path)
    collect(CollectConfig("roll", episodes=2, policy="rule", num_envs=2, seed=1), store, progress=False)
    entry = store.manifest("roll@v1").files[0]
    path = Path(store.file_path("roll", entry))
    good = path.read_bytes()
    path.write_bytes(b"corrupt")
    assert validate(store, "roll@v1") != []
    store.put_file("roll", entry, good)
    assert path.read_bytes() == good and validate(store, "roll@v1") == []
