"""``datasets validate`` and ``datasets diff``: integrity and comparison of versions."""

from __future__ import annotations

import hashlib

import numpy as np

from .store import DatasetStore, StoreError, arrow_schema


def validate(store: DatasetStore, dataset_id: str) -> list[str]:
    """Every problem found in a version (empty when it is sound).

    Recomputes each file's sha256 and size, checks the Arrow schema and row counts against the
    manifest, and checks that every episode's steps are contiguous from 0, that episodes do not
    repeat, and that each ends with a termination or a truncation (and only its last step does).
    """
    ident = store.resolve(dataset_id)
    manifest = store.manifest(ident)
    problems: list[str] = []
    expected_schema = arrow_schema()
    seen: set[int] = set()
    for entry in manifest.files:
        try:
            data = store.read_bytes(store.file_path(ident.name, entry))
        except StoreError as exc:
            problems.append(str(exc))
            continue
        if hashlib.sha256(data).hexdigest() != entry.sha256:
            problems.append(f"{entry.path}: sha256 mismatch (file changed after publishing)")
            continue
        if len(data) != entry.bytes:
            problems.append(f"{entry.path}: {len(data)} bytes, manifest says {entry.bytes}")
        try:
            table = store.parse_file(data, entry.path)
        except StoreError as exc:
            problems.append(str(exc))
            continue
        if not table.schema.equals(expected_schema, check_metadata=False):
            problems.append(f"{entry.path}: schema differs from the rollout schema")
            continue
        if table.num_rows != entry.rows:
            problems.append(f"{entry.path}: {table.num_rows} rows, manifest says {entry.rows}")
        problems += _episode_problems(entry.path, table, seen)
    if sum(f.rows for f in manifest.files) != manifest.rows:
        problems.append(f"manifest total rows {manifest.rows} differ from the sum over files")
    return problems


def _episode_problems(path: str, table, seen: set[int]) -> list[str]:
    episode = table.column("episode_id").to_numpy()
    step = table.column("step").to_numpy()
    ends = table.column("terminated").to_numpy() | table.column("truncated").to_numpy()
    problems = []
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    stops = np.r_[starts[1:], len(episode)]
    for a, b in zip(starts, stops, strict=True):
        e = int(episode[a])
        if e in seen:
            problems.append(f"{path}: episode {e} appears twice (not contiguous)")
        seen.add(e)
        if not np.array_equal(step[a:b], np.arange(b - a)):
            problems.append(f"{path}: episode {e} steps are not 0..{b - a - 1} in order")
        if not ends[b - 1] or ends[a:b - 1].any():
            problems.append(f"{path}: episode {e} does not end exactly at its last step")
    return problems


def diff(store: DatasetStore, a: str, b: str) -> dict:
    """What changed between two versions: files, rows, episodes, and statistics."""
    ma, mb = store.manifest(a), store.manifest(b)
    fa, fb = {f.sha256 for f in ma.files}, {f.sha256 for f in mb.files}
    out = {"a": ma.id, "b": mb.id, "rows": [ma.rows, mb.rows], "episodes": [ma.episodes, mb.episodes],
           "bytes": [ma.bytes, mb.bytes], "files_only_in_a": len(fa - fb),
           "files_only_in_b": len(fb - fa), "files_shared": len(fa & fb),
           "policy": [ma.provenance.get("policy"), mb.provenance.get("policy")],
           "feature_mean_change": {}}
    for name, sa in ma.statistics.get("features", {}).items():
        sb = mb.statistics.get("features", {}).get(name)
        if sb is not None:
            out["feature_mean_change"][name] = sb["mean"] - sa["mean"]
    for key in ("collisions", "overrides"):
        out[key] = [ma.statistics.get(key), mb.statistics.get(key)]
    return out
