"""``datasets episodes / filter / split / merge / compact / card``: the episode index and derived versions.

The work is done by :mod:`safelane.datasets.lifecycle` and :mod:`safelane.datasets.card`; this module
holds each action's options, its run and its text output (nothing heavy imported at import time).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from safelane.core.checks import check_range
from safelane.core.options import Command, Session, positional
from safelane.datasets.opening import open_store


def _recorded(session: Session) -> dict[str, str]:
    """What a derived version's operation records of the command that made it."""
    from safelane.core.provenance import code_version

    return {"command": session.command_line, "code_version": code_version()}


@dataclass(frozen=True)
class EpisodesOptions:
    """Options of ``safelane datasets episodes``."""

    id: str = positional()
    """NAME or NAME@vN."""
    where: str | None = None
    """Only the episodes this predicate keeps (as ``datasets filter --where``)."""
    limit: int = 20
    """Rows shown in the text output (--json prints every row)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _episodes(options: EpisodesOptions, session: Session) -> dict[str, Any]:
    from safelane.datasets.episodes import index_summary
    from safelane.datasets.where import episode_mask

    check_range("limit", options.limit, at_least=0)
    store = open_store(options.store)
    ident = store.resolve(options.id)
    index = store.episodes(ident)
    if options.where is not None:
        index = index.filter(episode_mask(index, options.where))
    return {"id": str(ident), "where": options.where, "summary": index_summary(index),
            "episodes": index.to_pylist()}


def _render_episodes(out: dict[str, Any], options: EpisodesOptions) -> str:
    s, rows = out["summary"], out["episodes"]
    head = f"{out['id']}: {s['episodes']} episode(s)" + (f" where {out['where']}" if out["where"] else "")
    if not rows:
        return head
    head += (f"; length mean {s['length_mean']:.1f}, return mean {s['return_mean']:.2f}, "
             f"{s['collision_episodes']} ending in a collision")
    columns = ("episode_id", "file", "row_start", "length", "return", "collision", "overrides", "seed",
               "n_traffic")
    lines = [head, "  " + "  ".join(f"{c:>10}" for c in columns)]
    for row in rows[:options.limit]:
        lines.append("  " + "  ".join(f"{row[c]:>10.2f}" if isinstance(row[c], float) else f"{row[c]!s:>10}"
                                      for c in columns))
    if len(rows) > options.limit:
        lines.append(f"  ... {len(rows) - options.limit} more (--limit N, or --json for all)")
    return "\n".join(lines)


EPISODES = Command(config=EpisodesOptions, run=_episodes, render=_render_episodes, progress=False,
                   config_file=False, to_json=lambda out: out,
                   description="The version's episode index: one row per episode (file, rows, length, "
                               "return, collision, overrides, seed, n_traffic), optionally filtered.")
"""``safelane datasets episodes``."""


@dataclass(frozen=True)
class FilterOptions:
    """Options of ``safelane datasets filter``."""

    id: str = positional()
    """NAME or NAME@vN to filter."""
    where: str
    """Episodes to keep: clauses joined by 'and', each 'collision', 'not collision', 'return > 50' or
    'n_traffic in 10..20' over the index's columns (episode_id, length, return, collision,
    responsible_collision, overrides, violations, terminated, seed, n_traffic)."""
    as_name: str | None = None
    """Dataset to publish to (``--as``; default NAME-filtered, so a bare NAME keeps meaning the source;
    ``--as NAME`` publishes the subset as the source's next version)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _filter(options: FilterOptions, session: Session) -> str:
    from safelane.datasets.lifecycle import filter_version

    return filter_version(open_store(options.store), options.id, options.where, options.as_name,
                          **_recorded(session))


FILTER = Command(config=FilterOptions, run=_filter, render=lambda version, options: version, progress=False,
                 config_file=False, to_json=None, aliases={"--as": "as_name"},
                 description="Publish the episodes a predicate keeps as a new version (whole files shared, "
                             "cut ones rewritten; the operation and its source in the provenance). Prints "
                             "its id.")
"""``safelane datasets filter``."""


@dataclass(frozen=True)
class SplitOptions:
    """Options of ``safelane datasets split``."""

    id: str = positional()
    """NAME or NAME@vN to split."""
    fractions: tuple[float, ...] = (0.8, 0.1, 0.1)
    """Shares of the episodes, summing to 1: three give PREFIX-train, -val, -test; two -train, -test."""
    seed: int = 0
    """Seed of the episode permutation."""
    as_name: str | None = None
    """Prefix of the new datasets (``--as``; default: the source's name)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _split(options: SplitOptions, session: Session) -> list[str]:
    from safelane.datasets.lifecycle import split_version

    return split_version(open_store(options.store), options.id, options.fractions, options.seed,
                         options.as_name,
                         **_recorded(session))


SPLIT = Command(config=SplitOptions, run=_split, render=lambda ids, options: "\n".join(ids), progress=False,
                config_file=False, to_json=lambda ids: {"ids": ids}, aliases={"--as": "as_name"},
                description="Split a version by episode (seeded) into new datasets PREFIX-train, -val, -test "
                            "(or -train, -test). Prints their ids.")
"""``safelane datasets split``."""


@dataclass(frozen=True)
class MergeOptions:
    """Options of ``safelane datasets merge``."""

    versions: tuple[str, ...] = positional()
    """Two or more versions, in order: the first's episode ids are kept, each later one's shifted past
    the ids so far where they overlap."""
    as_name: str
    """Dataset to publish the merge to (``--as``)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _merge(options: MergeOptions, session: Session) -> str:
    from safelane.datasets.lifecycle import merge_versions

    return merge_versions(open_store(options.store), list(options.versions), options.as_name,
                          **_recorded(session))


MERGE = Command(config=MergeOptions, run=_merge, render=lambda version, options: version, progress=False,
                config_file=False, to_json=None, aliases={"--as": "as_name"},
                description="Publish the episodes of two or more versions, in order, as a new version (same "
                            "columns and highway required; lineage to every source; its provenance records "
                            "each source's policy, epsilon, command and share). Prints its id.")
"""``safelane datasets merge``."""


@dataclass(frozen=True)
class CompactOptions:
    """Options of ``safelane datasets compact``."""

    id: str = positional()
    """NAME or NAME@vN to compact."""
    target_mb: float = 128.0
    """Size of each data file, MB (whole episodes; files already within half to twice it are shared)."""
    as_name: str | None = None
    """Dataset to publish to (``--as``; default NAME-compacted, so a bare NAME keeps meaning the source;
    ``--as NAME`` publishes it as the source's next version)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _compact(options: CompactOptions, session: Session) -> str:
    from safelane.datasets.lifecycle import compact_version

    return compact_version(open_store(options.store), options.id, options.target_mb, options.as_name,
                           **_recorded(session))


COMPACT = Command(config=CompactOptions, run=_compact, render=lambda version, options: version,
                  progress=False, config_file=False, to_json=None, aliases={"--as": "as_name"},
                  description="Publish a version again with its episodes in files of about --target-mb "
                              "(many small appends made few large files). Prints its id.")
"""``safelane datasets compact``."""


@dataclass(frozen=True)
class CardOptions:
    """Options of ``safelane datasets card``."""

    id: str = positional()
    """NAME or NAME@vN."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""


def _card(options: CardOptions, session: Session) -> tuple[str, str]:
    return open_store(options.store).write_card(options.id)


CARD = Command(config=CardOptions, run=_card,
               render=lambda paths, options: f"wrote {paths[0]} and {paths[1]}",
               progress=False, config_file=False,
               to_json=lambda paths: {"card": paths[0], "croissant": paths[1]},
               description="Write (again) a version's dataset card README-vN.md and its Croissant JSON-LD "
                           "croissant-vN.json in the dataset's directory, as every publish does.")
"""``safelane datasets card``."""
