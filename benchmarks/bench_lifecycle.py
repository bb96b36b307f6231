"""Episode index and lifecycle commands: seconds per operation on a real version.

Copies the version's dataset to a scratch store (so nothing is published in yours), then times, one
after the other: reading the episode index, reading the transitions (for comparison), ``filter``,
``split 0.8,0.1,0.1``, ``merge`` of two splits, ``compact`` to 256 MB files and ``validate`` of the
merge. Prints one JSON line per operation.

Usage::

    python benchmarks/bench_lifecycle.py --store /tmp/bigstore --dataset big1m
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def timed(name: str, run, **extra) -> object:
    start = time.perf_counter()
    out = run()
    seconds = round(time.perf_counter() - start, 2)
    print(json.dumps({"operation": name, "seconds": seconds, **extra}), flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--dataset", required=True, help="a dataset name; its latest version is used")
    args = parser.parse_args()

    from safelane.datasets.lifecycle import compact_version, filter_version, merge_versions, split_version
    from safelane.datasets.store import DatasetStore
    from safelane.datasets.validate import validate

    with tempfile.TemporaryDirectory(prefix="bench-lifecycle-") as scratch:
        shutil.copytree(Path(args.store) / args.dataset, Path(scratch) / args.dataset)
        store = DatasetStore(scratch)
        ident = str(store.resolve(args.dataset))
        m = store.manifest(ident)
        print(json.dumps({"version": ident, "rows": m.rows, "episodes": m.episodes, "files": len(m.files),
                          "mb": round(m.bytes / 1e6, 1)}))
        timed("episodes (the index)", lambda: store.episodes(ident))
        timed("read_table (every transition, verified)", lambda: store.read_table(ident).num_rows)
        kept = timed("filter 'not collision and n_traffic in 10..20'",
                     lambda: filter_version(store, ident, "not collision and n_traffic in 10..20"))
        print(json.dumps({"filter_kept_episodes": store.manifest(kept).episodes}))
        parts = timed("split 0.8,0.1,0.1", lambda: split_version(store, ident, (0.8, 0.1, 0.1), seed=0))
        merged = timed("merge train + test", lambda: merge_versions(store, [parts[0], parts[2]], "merged"))
        timed("compact --target-mb 256", lambda: compact_version(store, ident, 256.0, as_name="compacted"),
              files_before=len(m.files))
        problems = timed("validate (the merge)", lambda: validate(store, merged))
        assert problems == [], problems


if __name__ == "__main__":
    main()
