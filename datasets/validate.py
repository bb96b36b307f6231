"""``datasets validate`` and ``datasets diff``: integrity and comparison of versions."""

from __future__ import annotations

import hashlib

import numpy as np

from safelane.core.definitions import STATE_DIM
from safelane.core.episode import episode_starts
from safelane.core.errors import SafelaneError

from .episodes import SOURCE_COLUMNS, index_of
from .ids import DatasetId, parse_id
from .lifecycle import check_operation, missing_sources
from .schema import CAUSE_NAMES, N_CANDIDATES, ORACLE_COLUMNS, groups_of
from .store import DatasetStore, FileEntry, Manifest, StoreError, rollout_schema_of

STATISTICS_KEYS = ("features", "reward", "action_counts", "overrides", "collisions", "truncations")
"""What every manifest's statistics hold."""


def validate(store: DatasetStore, dataset_id: str) -> list[str]:
    """Every problem found in a version (empty when it is sound).

    Checks the manifest (readable, its id matching its file name, totals equal to the sums over its
    files, statistics complete), its parents (present, of the same dataset, older, their files
    inherited), each file (named by its sha256, which is recomputed, with its size, the rollout
    schema, the rows and episodes the manifest records, and its episode index), every episode (steps
    contiguous from 0, not repeated, ending with a termination or a truncation at its last step only)
    and a derived version's operation record and sources.
    """
    ident = store.resolve(dataset_id)
    try:
        manifest = store.manifest(ident)
    except StoreError as exc:
        return [str(exc)]
    problems = _manifest_problems(store, ident, manifest)
    seen: set[int] = set()
    oracle_lengths: set[tuple[int, ...]] = set()
    groups: set[tuple[str, ...]] = set()
    for entry in manifest.files:
        if entry.path != f"files/{entry.sha256}.parquet":
            problems.append(f"{entry.path}: file name does not match its recorded sha256")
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
        if rollout_schema_of(table.schema) is None:
            problems.append(f"{entry.path}: schema differs from the rollout schema")
            continue
        if ORACLE_COLUMNS[0] in table.schema.names:
            problems += oracle_problems(entry.path, table, oracle_lengths)
        else:
            oracle_lengths.add(())
        groups.add(groups_of(table.schema.names))
        problems += counterfactual_problems(entry.path, table)
        if table.num_rows != entry.rows:
            problems.append(f"{entry.path}: {table.num_rows} rows, manifest says {entry.rows}")
        episodes = len(np.unique(table.column("episode_id").to_numpy()))
        if episodes != entry.episodes:
            problems.append(f"{entry.path}: {episodes} episodes, manifest says {entry.episodes}")
        problems += episode_problems(entry.path, table, seen)
        problems += attribution_problems(entry.path, table)
        problems += stored_index_problems(store, ident, entry, table)
    if len(oracle_lengths) > 1:
        problems.append("files differ in their oracle columns (present in some, or of another horizon)")
    if len(groups) > 1:
        problems.append("files differ in their optional columns (" +
                        " vs ".join(", ".join(g) or "none" for g in sorted(groups)) + ")")
    recorded = tuple(g for g in ("counterfactual", "propensity") if g in manifest.provenance)
    present = tuple(g for g in ("counterfactual", "propensity") if any(g in f for f in groups))
    if groups and recorded != present:
        problems.append(f"provenance records columns {', '.join(recorded) or 'none'} but the files hold "
                        f"{', '.join(present) or 'none'}")
    return problems


def counterfactual_problems(path: str, table) -> list[str]:
    """Counterfactual and propensity columns of one file: probabilities in [0, 1], a label all or none.

    A row's ``cf_risk`` is NaN in all 8 entries (a step not labelled) or in none.
    """
    names, problems = table.schema.names, []
    if "cf_risk" in names:
        column = table.column("cf_risk").combine_chunks()
        risk = column.flatten().to_numpy(zero_copy_only=False).reshape(-1, N_CANDIDATES)
        missing = np.isnan(risk)
        if (missing.any(axis=1) != missing.all(axis=1)).any():
            problems.append(f"{path}: cf_risk is NaN in some candidates of a row but not all")
        if not ((risk[~missing] >= 0) & (risk[~missing] <= 1)).all():
            problems.append(f"{path}: cf_risk holds values outside [0, 1]")
    if "policy_prob" in names:
        prob = table.column("policy_prob").to_numpy()
        if not ((prob > 0) & (prob <= 1)).all():
            problems.append(f"{path}: policy_prob holds values outside (0, 1]")
    return problems


def stored_index_problems(store: DatasetStore, ident: DatasetId, entry: FileEntry, table) -> list[str]:
    """A data file's episode index: present, matching its sha256, and equal to the file's own episodes."""
    if entry.index_sha256 is None:
        return []  # published before the index existed: it is computed when asked for
    try:
        stored = store.file_index(ident, entry)
    except StoreError as exc:
        return [str(exc)]
    if not stored.equals(index_of(table.select(list(SOURCE_COLUMNS)))):
        return [f"{entry.path}: its episode index differs from its episodes"]
    return []


def oracle_problems(path: str, table, lengths: set[tuple[int, ...]]) -> list[str]:
    """Oracle columns of one file: probabilities in [0, 1], finite futures, one horizon k per row.

    Adds the file's ``(k, k * 20)`` to ``lengths`` (every file of a version must agree).
    """
    problems = []
    p_within = table.column(ORACLE_COLUMNS[0]).to_numpy()
    p_step = table.column(ORACLE_COLUMNS[1]).combine_chunks()
    future = table.column(ORACLE_COLUMNS[2]).combine_chunks()
    k, kd = (np.unique(c.value_lengths().to_numpy(zero_copy_only=False)) for c in (p_step, future))
    if len(k) != 1 or len(kd) != 1 or k[0] < 1 or kd[0] != k[0] * STATE_DIM:
        problems.append(f"{path}: oracle columns of unequal lengths ({k.tolist()} steps, {kd.tolist()} "
                        "future values per row)")
    else:
        lengths.add((int(k[0]), int(kd[0])))
    flat = (c.flatten().to_numpy(zero_copy_only=False) for c in (p_step, future))
    return problems + [f"{path}: {p}" for p in oracle_value_problems(p_within, *flat)]


def oracle_value_problems(p_within: np.ndarray, p_step: np.ndarray, mean_future: np.ndarray) -> list[str]:
    """Oracle values out of their domain: probabilities outside [0, 1] (or NaN), non-finite futures."""
    problems = []
    probs = np.concatenate([np.ravel(p_within), np.ravel(p_step)])
    if not ((probs >= 0) & (probs <= 1)).all():  # NaN fails too
        problems.append("oracle probabilities outside [0, 1]")
    if not np.isfinite(mean_future).all():
        problems.append("oracle mean future holds NaN or infinite values")
    return problems


def _manifest_problems(store: DatasetStore, ident: DatasetId, manifest: Manifest) -> list[str]:
    problems = []
    if manifest.id != str(ident):
        problems.append(f"manifest id {manifest.id!r} does not match its file name ({ident})")
    for key in ("rows", "episodes", "bytes"):
        total = sum(getattr(f, key) for f in manifest.files)
        if total != getattr(manifest, key):
            problems.append(f"manifest total {key} {getattr(manifest, key)} differ from the sum over "
                            f"files ({total})")
    missing = [k for k in STATISTICS_KEYS if k not in manifest.statistics]
    if missing:
        problems.append(f"manifest statistics lack {', '.join(missing)}")
    for parent in manifest.parents:
        problems += _parent_problems(store, ident, manifest, parent)
    problems += check_operation(manifest)
    problems += [f"source {s} of the operation is missing or unreadable"
                 for s in missing_sources(store, manifest)]
    return problems


def _parent_problems(store: DatasetStore, ident: DatasetId, manifest: Manifest, parent: str) -> list[str]:
    try:
        pid = parse_id(parent)
    except SafelaneError:
        return [f"parent {parent!r} is not a dataset id"]
    if pid.name != ident.name:
        return [f"parent {parent} belongs to another dataset"]
    if pid.version is None or pid.version >= ident.version:
        return [f"parent {parent} is not an older version of {ident.name} (a cycle or a forward link)"]
    try:
        inherited = store.manifest(pid).files
    except StoreError as exc:
        return [f"parent {parent} is missing or unreadable ({exc})"]
    if manifest.files[:len(inherited)] != inherited:
        return [f"parent {parent}'s files are not the first files of {ident}"]
    return []


def attribution_problems(path: str, table) -> list[str]:
    """Problems of the collision attribution of one table.

    A known cause exactly on collision rows, the ego's responsibility and the vehicle hit only there,
    costs finite and >= 0.
    """
    collision = table.column("collision").to_numpy(zero_copy_only=False)
    cause = np.asarray(table.column("collision_cause").to_pylist(), dtype=object)
    problems = []
    unknown = sorted(set(cause.tolist()) - set(CAUSE_NAMES))
    if unknown:
        problems.append(f"{path}: collision_cause holds {unknown[0]!r}, not one of {', '.join(CAUSE_NAMES)}")
    if ((cause == "none") == collision).any():
        problems.append(f"{path}: collision_cause is not 'none' exactly on the rows without a collision")
    responsible = np.asarray(table.column("ego_responsible").to_pylist(), dtype=object)
    if any(r is True for r in responsible[~collision]):
        problems.append(f"{path}: ego_responsible is true on a row without a collision")
    if (table.column("collision_vehicle").to_numpy()[~collision] != -1).any():
        problems.append(f"{path}: collision_vehicle names a vehicle on a row without a collision")
    cost = table.column("cost").to_numpy()
    if not (np.isfinite(cost) & (cost >= 0)).all():
        problems.append(f"{path}: cost holds a negative or non-finite value")
    return problems


def episode_problems(path: str, table, seen: set[int]) -> list[str]:
    """Problems of the episodes in one table: steps out of order, repeats, wrong ends."""
    episode = table.column("episode_id").to_numpy()
    step = table.column("step").to_numpy()
    ends = table.column("terminated").to_numpy() | table.column("truncated").to_numpy()
    problems = []
    starts = episode_starts(episode)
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
    """What changed between two versions: files, rows, episodes (by id), statistics and how they relate."""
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
    ids_a, ids_b = (set(store.episodes(m.id).column("episode_id").to_pylist()) for m in (ma, mb))
    out.update(episodes_in_both=len(ids_a & ids_b), episodes_only_in_a=len(ids_a - ids_b),
               episodes_only_in_b=len(ids_b - ids_a), operation=[_operation_name(ma), _operation_name(mb)],
               relation=relation(ma, mb))
    return out


def _operation_name(manifest: Manifest) -> str | None:
    operation = manifest.provenance.get("operation")
    return operation.get("name") if isinstance(operation, dict) else None


def relation(ma: Manifest, mb: Manifest) -> str:
    """How two versions are related, in words: one made from the other, a parent, or none known."""
    for x, y in ((ma, mb), (mb, ma)):
        operation = y.provenance.get("operation")
        if x.id in y.sources and isinstance(operation, dict):
            args = {k: v for k, v in operation.items() if k in ("where", "fractions", "seed", "part",
                                                                "target_mb", "episode_id_shift")}
            shown = ", ".join(f"{k}={v}" for k, v in args.items())
            inputs = ", ".join([*operation["sources"], *([shown] if shown else [])])
            return f"{y.id} = {operation['name']}({inputs})"
        if x.id in y.parents:
            return f"{y.id} extends {x.id}"
    return "no direct relation"
