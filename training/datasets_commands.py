"""``datasets ACTION``: inspect, validate, compare, export and import versions of the rollout store.

The work is done by :mod:`safelane.datasets` (store, validate, publishing); this module holds each
action's options, its run and its text output. It imports nothing heavy at import time, so these
commands start without torch, Lightning or the simulator.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

from safelane.core.options import Command, Session, named_from, positional
from safelane.datasets.formats import COST_DEFINITIONS, DEFAULT_COSTS, format_named, format_names
from safelane.datasets.opening import open_store


@dataclass(frozen=True)
class ListOptions:
    """Options of ``safelane datasets list``."""

    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


@dataclass(frozen=True)
class Listing:
    """Every version, and the ones whose manifest could not be read."""

    versions: list[dict[str, Any]]
    """id, rows, episodes and created_at of each readable version."""
    unreadable: list[str] = field(default_factory=list)
    """One line per manifest that could not be read."""


def _list(options: ListOptions, session: Session) -> Listing:
    import sys

    from safelane.core.options import one_line
    from safelane.datasets.errors import StoreError

    store, listing = open_store(options.store), Listing([])
    for name in store.names():
        for v in store.versions(name):
            try:
                m = store.manifest(f"{name}@v{v}")
            except StoreError as exc:
                listing.unreadable.append(str(exc))
                print(f"safelane datasets list: {one_line(str(exc))}", file=sys.stderr)
                continue
            listing.versions.append({"id": m.id, "rows": m.rows, "episodes": m.episodes,
                                     "created_at": m.created_at})
    return listing


def _render_list(listing: Listing, options: ListOptions) -> str:
    return "\n".join(f"{v['id']}\t{v['rows']} rows\t{v['episodes']} episodes\t{v['created_at']}"
                     for v in listing.versions)


LIST = Command(config=ListOptions, run=_list, render=_render_list, progress=False, config_file=False,
               exit_code=lambda listing: 1 if listing.unreadable else 0,
               description="One version id per line, with rows, episodes and date. Exits 1 if a manifest "
                           "cannot be read (each named on stderr).")
"""``safelane datasets list``."""


@dataclass(frozen=True)
class VersionOptions:
    """Options of ``safelane datasets show`` and ``datasets validate``: one version."""

    id: str = positional()
    """NAME or NAME@vN."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _show(options: VersionOptions, session: Session):
    store = open_store(options.store)
    manifest = store.manifest(options.id)
    return manifest, store.lineage_text(manifest.id)


def _whole_version(prov: dict, key: str) -> object:
    """A provenance field as it holds for the whole version: ``mixed`` where its sources differ.

    A merge keeps only what all its sources record alike, so a field a mixture lacks is ``mixed``; a
    manifest of an older merge lists its sources' provenance as ``merged_provenance``.
    """
    merged = prov.get("merged_provenance")
    if isinstance(merged, list) and len({json.dumps(p.get(key), sort_keys=True) for p in merged
                                         if isinstance(p, dict)}) > 1:
        return "mixed"
    from safelane.datasets.mixture import parts_of

    if key not in prov and len({str(c.get("source")) for c in parts_of(prov)}) > 1:
        return "mixed"
    value = prov.get(key)
    return "-" if value is None else value


def _render_show(shown, options: VersionOptions) -> str:
    from safelane.datasets.mixture import is_mixture, parts_of, summary

    m, lineage = shown
    prov, st = m.provenance, m.statistics
    reward = st.get("reward")
    mean = f"{reward['mean']:.3f}" if isinstance(reward, dict) and isinstance(reward.get("mean"),
                                                                                int | float) else "?"
    field = lambda key: _whole_version(prov, key)  # noqa: E731
    op = prov.get("operation") if isinstance(prov.get("operation"), dict) else None
    parts = parts_of(prov)
    return "\n".join([
        f"{m.id}: {m.rows} rows, {m.episodes} episodes, {m.bytes:,} bytes in {len(m.files)} file(s)",
        f"  created  {m.created_at}; schema {m.schema_version}",
        *([f"  parents  {', '.join(m.parents) or 'none'}"] if op is None or m.parents else []),
        *([f"  made by  datasets {op.get('name')} of {', '.join(map(str, op.get('sources', [])))}: "
           f"{op.get('command') or '-'}"] if op is not None else []),
        f"  lineage  {lineage}",
        f"  policy   {field('policy')}  checkpoint sha256 {field('policy_checkpoint_sha256')}",
        *([f"  mixture  {summary(parts)}"] if is_mixture(parts) else []),
        f"  command  {field('command') if op is None else (op.get('command') or '-')}",
        f"  code     {field('code_version')}; seed {field('seed')}",
        *[f"  {key:<8} {_group_line(prov[key])}" for key in ("oracle", "counterfactual", "propensity")
          if isinstance(prov.get(key), dict)],
        f"  collisions {st.get('collisions')}, overrides {st.get('overrides')}, "
        f"truncations {st.get('truncations')}; reward mean {mean}"])


def _group_line(record: dict) -> str:
    """An optional column group's record on one line (``samples 4, horizon 5, every 2, ...``)."""
    return ", ".join(f"{k} {v}" for k, v in sorted(record.items()))


SHOW = Command(config=VersionOptions, run=_show, render=_render_show, progress=False, config_file=False,
               to_json=lambda shown: json.loads(shown[0].to_json()),
               description="Rows, episodes, size, parents and lineage, provenance and statistics of a "
                           "version; --json prints its whole manifest.")
"""``safelane datasets show``."""


@dataclass(frozen=True)
class Validation:
    """The outcome of ``datasets validate``."""

    id: str
    """The version checked."""
    rows: int
    """Rows its manifest records."""
    problems: list[str]
    """Every problem found (empty when sound)."""


def _validate(options: VersionOptions, session: Session) -> Validation:
    from safelane.datasets.validate import validate

    store = open_store(options.store)
    problems = validate(store, options.id)
    ident = store.resolve(options.id)
    return Validation(str(ident), 0 if problems else store.manifest(ident).rows, problems)


def _render_validate(result: Validation, options: VersionOptions) -> str:
    if result.problems:
        return "\n".join([f"{result.id}: {len(result.problems)} problem(s)",
                          *(f"  {line}" for line in result.problems)])
    return f"{result.id}: ok ({result.rows} rows verified)"


VALIDATE = Command(config=VersionOptions, run=_validate, render=_render_validate, progress=False,
                   config_file=False, exit_code=lambda result: 1 if result.problems else 0,
                   description="Recompute every file's sha256 and check the manifest, schema, rows and "
                               "episodes of a version. Exits 1 and lists the problems if any.")
"""``safelane datasets validate``."""


@dataclass(frozen=True)
class DiffOptions:
    """Options of ``safelane datasets diff``."""

    a: str = positional()
    """The first version, NAME@vN."""
    b: str = positional()
    """The second version."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _diff(options: DiffOptions, session: Session) -> dict[str, Any]:
    from safelane.datasets.validate import diff

    return diff(open_store(options.store), options.a, options.b)


def _render_diff(out: dict[str, Any], options: DiffOptions) -> str:
    changed = sorted(out["feature_mean_change"].items(), key=lambda kv: -abs(kv[1]))[:5]
    return "\n".join([
        f"{out['a']} -> {out['b']}: rows {out['rows'][0]} -> {out['rows'][1]}, episodes "
        f"{out['episodes'][0]} -> {out['episodes'][1]}, files shared {out['files_shared']}, only in "
        f"{out['a']} {out['files_only_in_a']}, only in {out['b']} {out['files_only_in_b']}",
        f"  {out['relation']}; episode ids in both {out['episodes_in_both']}, only in {out['a']} "
        f"{out['episodes_only_in_a']}, only in {out['b']} {out['episodes_only_in_b']}",
        f"  policy {out['policy'][0]} -> {out['policy'][1]}; collisions {out['collisions'][0]} -> "
        f"{out['collisions'][1]}; overrides {out['overrides'][0]} -> {out['overrides'][1]}",
        "  largest feature mean changes: " + ", ".join(f"{k} {v:+.3f}" for k, v in changed)])


DIFF = Command(config=DiffOptions, run=_diff, render=_render_diff, progress=False, config_file=False,
               to_json=lambda out: out,
               description="Compare two versions: rows, episodes, shared files, policy, collisions, "
                           "overrides and the largest changes of the feature means.")
"""``safelane datasets diff``."""


@dataclass(frozen=True)
class ExportOptions:
    """Options of ``safelane datasets export-mcap``."""

    id: str = positional()
    """NAME or NAME@vN."""
    out: str
    """The .mcap file to write (replaced atomically)."""
    episodes: tuple[int, ...] | None = None
    """Episode ids to write, e.g. 0,3 (default: all)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""
    start_time: str | None = None
    """ISO 8601 time of the first step, e.g. 2026-12-17T06:00:00Z (default: the version's creation time)."""
    predictor: str | None = None
    """A predictor.safetensors whose k-step futures are written as a second scene channel."""
    layout: str | None = None
    """Also write a Foxglove layout (JSON, import it in Foxglove) for the file to this path."""


@dataclass(frozen=True)
class ExportResult:
    """What ``datasets export-mcap`` wrote."""

    id: str
    """The version exported."""
    steps: int
    """Steps written."""
    out: str
    """The MCAP file."""
    layout: str | None
    """The Foxglove layout file, if asked for."""


def predicted_futures(artifact: str):
    """A function giving, for each row of a rollout frame, the predictor's futures as ghost positions.

    Row ``t`` of an episode is predicted from the ``h`` pairs ``(s, a)`` up to it, the history padded
    with the episode's first pair (as the learned safety module does during training).
    """
    import numpy as np

    from safelane.core.episode import episode_starts
    from safelane.core.scene import future_positions
    from safelane.predictor.artifact import FrozenPredictor, environment_expectations

    def futures(frame, highway) -> list:
        predictor = FrozenPredictor.load(artifact, expect=environment_expectations(highway))
        h = int(predictor.metadata["history"])
        states = np.stack(frame["state"].to_numpy()).astype(np.float32)
        actions = frame["action"].to_numpy().astype(np.int64)
        episode = frame["episode_id"].to_numpy()
        start = episode_starts(episode)
        first = np.repeat(start, np.diff(np.r_[start, len(frame)]))
        rows = np.maximum(np.arange(len(frame))[:, None] + np.arange(1 - h, 1)[None, :], first[:, None])
        predicted = predictor.predict(states[rows], actions[rows]) if len(frame) else np.zeros((0, 1, 20))
        return [future_positions(p, highway.dt_s, highway.sensing_range_m, current=s)
                for p, s in zip(predicted, states, strict=True)]

    return futures


def _export(options: ExportOptions, session: Session) -> ExportResult:
    from safelane.core.fileio import check_file_target, write_text_atomic
    from safelane.datasets.mcap_versions import export_mcap_version

    check_file_target(options.out, "out")
    if options.layout is not None:
        check_file_target(options.layout, "layout")
    episodes = None if options.episodes is None else list(options.episodes)
    predicted = None if options.predictor is None else predicted_futures(options.predictor)
    ident, n = export_mcap_version(open_store(options.store), options.id, options.out, episodes,
                                   start_time=options.start_time, predicted=predicted)
    if options.layout is not None:
        from safelane.datasets.mcap import foxglove_layout

        write_text_atomic(options.layout, json.dumps(foxglove_layout(), indent=2) + "\n")
    return ExportResult(ident, n, options.out, options.layout)


def _render_export(done: ExportResult, options: ExportOptions) -> str:
    layout = f"\nFoxglove layout: {done.layout} (Layouts > Import from file)" if done.layout else ""
    return f"wrote {done.steps} steps of {done.id} to {done.out}{layout}"


EXPORT_MCAP = Command(config=ExportOptions, run=_export, progress=False, config_file=False,
                      render=_render_export,
                      description="Write a version (or some of its episodes) as MCAP for Foxglove: the "
                                  "step channel, a 3D scene of the road and the vehicles, the ego's frame "
                                  "transforms, real timestamps and the version's provenance; with "
                                  "--predictor also the predictor's futures, with --layout a Foxglove "
                                  "layout (3D scene, speed and gap plots, the step table).")
"""``safelane datasets export-mcap``."""


@dataclass(frozen=True)
class ExportFormatOptions:
    """Options of ``safelane datasets export``."""

    id: str = positional()
    """NAME or NAME@vN."""
    format: str = named_from(format_names)
    """The format to write: one of {names} (docs/datasets.md lists what each writes)."""
    out: str
    """A directory or a file, as the format writes (docs/datasets.md)."""
    episodes: tuple[int, ...] | None = None
    """Episode ids to write, e.g. 0,3 (default: all)."""
    costs: str = DEFAULT_COSTS
    """The safe-RL cost per transition the minari and d4rl-hdf5 exports write (``costs``):
    ``rule+collision`` (1 on a rule violation or a collision), ``rule`` (the simulator's cost column)
    or ``collision``."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""

    def __post_init__(self) -> None:
        from safelane.core.errors import ConfigError

        chosen = format_named(self.format)
        if self.costs not in COST_DEFINITIONS:
            raise ConfigError(f"costs must be one of {', '.join(COST_DEFINITIONS)}, got {self.costs!r}")
        if self.costs != DEFAULT_COSTS and not chosen.costs:
            raise ConfigError(f"--costs is for the formats that write costs (minari, d4rl-hdf5), not "
                              f"{self.format}")


def _export_format(options: ExportFormatOptions, session: Session) -> dict[str, Any]:
    import importlib

    from safelane.core.checks import require_modules
    from safelane.core.fileio import check_directory, check_file_target

    chosen = format_named(options.format)
    require_modules(f"export to {chosen.name}", chosen.needs, chosen.extra)
    episodes = None if options.episodes is None else list(options.episodes)
    check = check_directory if chosen.target == "directory" else check_file_target
    out = check(options.out, "out")
    module, _, function = chosen.writer.partition(":")
    writer = getattr(importlib.import_module(module), function)
    kwargs = {"costs": options.costs} if chosen.costs else {}
    ident, n = writer(open_store(options.store), options.id, out, episodes, **kwargs)
    return {"format": chosen.name, "dataset_id": ident, chosen.counted: n, "out": options.out}


def _render_export_format(done: dict[str, Any], options: ExportFormatOptions) -> str:
    chosen = format_named(done["format"])
    return chosen.written.format(dataset_id=done["dataset_id"], count=done[chosen.counted], out=done["out"])


EXPORT = Command(config=ExportFormatOptions, run=_export_format, render=_render_export_format, progress=False,
                 to_json=lambda done: done,
                 config_file=False,
                 description="Write a version (or some episodes) in a format other tools load (a Minari "
                             "dataset, a D4RL-style HDF5 file, ...; docs/datasets.md). Observations are "
                             "the env's normalized states; the physical states, cost, override, "
                             "rule_violation, collision and policy_action travel as extra fields. Minari "
                             "and HDF5 need the offline extra (h5py, minari).")
"""``safelane datasets export``."""


@dataclass(frozen=True)
class ImportOptions:
    """Options of ``safelane datasets import-mcap``."""

    path: str = positional()
    """An .mcap written by export-mcap."""
    dataset: str
    """Dataset name of the new version."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _import(options: ImportOptions, session: Session) -> str:
    from safelane.datasets.mcap_versions import import_mcap_version

    return import_mcap_version(open_store(options.store, existing=False), options.dataset, options.path,
                               command=session.command_line)


IMPORT_MCAP = Command(config=ImportOptions, run=_import, render=lambda version, options: version,
                      progress=False, config_file=False, to_json=None,
                      description="Read the step channel of an MCAP file back and publish it as a new "
                                  "version (checked first: refused unless it would pass validate).")
"""``safelane datasets import-mcap``."""


@dataclass(frozen=True)
class PushOptions:
    """Options of ``safelane datasets push``."""

    id: str = positional()
    """NAME or NAME@vN to copy, with every version it descends from."""
    to: str
    """The destination store: a directory or s3://bucket/prefix."""
    store: str | None = None
    """The source store (default $SAFELANE_STORE or ./data)."""


@dataclass(frozen=True)
class PullOptions:
    """Options of ``safelane datasets pull``."""

    id: str = positional()
    """NAME or NAME@vN to copy, with every version it descends from."""
    origin: str
    """The source store (``--from``): a directory or s3://bucket/prefix."""
    store: str | None = None
    """The destination store (default $SAFELANE_STORE or ./data)."""


def _push(options: PushOptions, session: Session):
    from safelane.datasets.transfer import copy_version

    return copy_version(open_store(options.store), open_store(options.to, existing=False), options.id)


def _pull(options: PullOptions, session: Session):
    from safelane.datasets.transfer import copy_version

    return copy_version(open_store(options.origin), open_store(options.store, existing=False), options.id)


def _render_transfer(done, options) -> str:
    copied = ", ".join(done.copied) or "nothing new"
    present = f"; already there: {', '.join(done.present)}" if done.present else ""
    return (f"{done.id}: copied {copied} ({done.files_copied} file(s), {done.bytes_copied:,} bytes; "
            f"{done.files_present} file(s) already there, verified){present}")


_TRANSFER_HELP = ("with every version it descends from, oldest first: data files verified against their "
                  "sha256 on arrival, each manifest written last at the same NAME@vN. Idempotent and "
                  "resumable (a rerun copies only what is missing); a destination whose NAME@vN differs is "
                  "refused before anything is written.")
PUSH = Command(config=PushOptions, run=_push, render=_render_transfer, progress=False, config_file=False,
               to_json=lambda done: asdict(done),
               description="Copy a version from --store to --to (a directory or s3://bucket/prefix) "
                           + _TRANSFER_HELP)
"""``safelane datasets push``."""
PULL = Command(config=PullOptions, run=_pull, render=_render_transfer, progress=False, config_file=False,
               to_json=lambda done: asdict(done), aliases={"--from": "origin"},
               description="Copy a version from --from (a directory or s3://bucket/prefix) to --store "
                           + _TRANSFER_HELP)
"""``safelane datasets pull``."""


@dataclass(frozen=True)
class GcOptions:
    """Options of ``safelane datasets gc``."""

    older_than: str
    """Grace period, e.g. 90s, 30m, 12h, 7d: younger unreferenced files are kept (a publish in progress
    may own them); use one longer than your longest publish."""
    dry_run: bool = False
    """List what would be removed, remove nothing."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _gc(options: GcOptions, session: Session):
    from safelane.core.errors import ConfigError
    from safelane.datasets.transfer import collect_garbage, parse_duration

    try:
        grace = parse_duration(options.older_than)
    except ValueError as exc:
        raise ConfigError(f"older_than: {exc}") from None
    return collect_garbage(open_store(options.store), grace, options.dry_run)


def _render_gc(out, options: GcOptions) -> str:
    verb = "would remove" if options.dry_run else "removed"
    lines = [f"{verb} {len(out.removed)} unreferenced file(s); kept {out.referenced} referenced and "
             f"{out.kept_young} younger than {options.older_than}",
             *(f"  {path}" for path in out.removed),
             *(f"  skipped {line}" for line in out.skipped),
             *(f"  kept {out.kept_for_publish} file(s) a publish in progress may own ({line})"
               for line in out.publishing[:1]),
             *(f"  left alone while publishing: {line}" for line in out.publishing[1:]),
             *([f"  put back {out.put_back} file(s) an interrupted gc had set aside"]
               if out.put_back else [])]
    return "\n".join(lines)


GC = Command(config=GcOptions, run=_gc, render=_render_gc, progress=False, config_file=False,
             to_json=lambda out: asdict(out), exit_code=lambda out: 1 if out.skipped else 0,
             description="Remove data files no manifest references and temporaries of interrupted "
                         "publishes, once older than --older-than. Never a referenced file, never a younger "
                         "one, nothing of a dataset a running publish writes to; a dataset with an "
                         "unreadable manifest is skipped (exit 1).")
"""``safelane datasets gc``."""
