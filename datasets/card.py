"""Dataset cards: a ``README.md`` and Croissant JSON-LD metadata for every published version.

Written by :meth:`safelane.datasets.store.DatasetStore.write_card` into the dataset's directory as
``README-v<N>.md`` and ``croissant-v<N>.json``, right after the version's manifest (and again by
``datasets card ID``): what the version is, how it was
collected (policy, checkpoint hash, command, highway), its schema with units, its statistics, its
lineage, a license field and how to load it without safelane (pandas, DuckDB, polars). The Croissant
file (``croissant.json``, `Croissant 1.0 <http://mlcommons.org/croissant/1.0>`_) describes the same
files and columns for dataset search engines and loaders (``mlcroissant``). Both sit in the dataset
directory, so every path in them is relative to it, the same for the card's snippets and the
Croissant file set (``mlcroissant`` reads the records from there).
"""

from __future__ import annotations

import json
from typing import Any

from . import mixture
from .croissant_context import CONTEXT
from .formats import FORMATS
from .schema import (
    COLUMN_DOCS,
    COLUMN_ORDER,
    OPTIONAL_GROUPS,
    ORACLE_COLUMNS,
    RAGGED_COLUMNS,
    SCALAR_COLUMNS,
    STRING_COLUMNS,
    VECTOR_COLUMNS,
)

NO_LICENSE = "not stated (the provenance records none; add one before you share the data)"
"""The card's license line when the version's provenance has no ``license``."""
_DTYPES = {"int": "sc:Integer", "flo": "sc:Float", "boo": "sc:Boolean"}


def card_paths(dataset_dir: str, version: int) -> tuple[str, str]:
    """The card and the Croissant file of version ``version`` in a dataset directory."""
    return f"{dataset_dir}/README-v{version}.md", f"{dataset_dir}/croissant-v{version}.json"


def columns_of(provenance: dict[str, Any] | bool) -> list[tuple[str, str, bool]]:
    """(name, Croissant data type, repeated) of every column of a version's files.

    ``provenance`` is the manifest's (its optional groups' keys say which columns the files hold), or a
    bool: with the oracle columns or without (and without the other groups).
    """
    if isinstance(provenance, bool):
        provenance = {"oracle": {}} if provenance else {}
    scalar = {name: _DTYPES[dtype[:3]] for name, dtype in SCALAR_COLUMNS}
    scalar |= {"policy_prob": "sc:Float"}
    optional = tuple(c for group, cols in OPTIONAL_GROUPS.items() if group in provenance for c in cols)
    out = []
    for name in COLUMN_ORDER + optional:
        if name in scalar:
            out.append((name, scalar[name], False))
        elif name in STRING_COLUMNS:
            out.append((name, "sc:Text", False))
        elif name == "cf_allowed":
            out.append((name, "sc:Boolean", True))
        else:  # vectors, ragged lists, the oracle's futures and the candidates' risks: lists of float32
            out.append((name, "sc:Float", name in VECTOR_COLUMNS + RAGGED_COLUMNS + ORACLE_COLUMNS[1:]
                        + ("cf_risk",)))
    return out


def card_markdown(manifest, lineage: str, episodes: dict[str, Any], files: list[str]) -> str:
    """The README.md of a version.

    Args:
        manifest: its :class:`~safelane.datasets.store.Manifest`.
        lineage: its lineage, every ancestor (``DatasetStore.lineage_text``).
        episodes: :func:`~safelane.datasets.episodes.index_summary` of its episode index.
        files: its data files relative to the dataset directory.
    """
    p, s = manifest.provenance, manifest.statistics
    lines = [f"# {manifest.id}", "",
             f"{manifest.rows:,} transitions in {manifest.episodes:,} episodes "
             f"({manifest.bytes / 1e6:.1f} MB, "
             f"{len(manifest.files)} Parquet file(s)) of a three-lane highway driven by the policy "
             f"`{p.get('policy', 'unknown')}`; published {manifest.created_at} by safelane "
             f"{p.get('code_version', '(version not recorded)')}, schema {manifest.schema_version}.", "",
             f"**License:** {p.get('license', NO_LICENSE)}", "", "## How it was made", ""]
    lines += _how_made(p)
    lines += ["", "## Lineage", "", f"`{lineage}`", ""]
    lines += ["## Statistics", "", *_statistics(s, episodes), "", "## Highway", ""]
    highway = sorted(p.get("highway", {}).items())
    lines += [f"- `{k}`: {json.dumps(v)}" for k, v in highway] or ["- not recorded"]
    lines += ["", "## Schema (one row per transition)", "", "| column | type | unit | meaning |",
              "|---|---|---|---|"]
    for name, dtype, repeated in columns_of(p):
        unit, meaning = COLUMN_DOCS.get(name, ("-", ""))
        lines.append(f"| `{name}` | {dtype.removeprefix('sc:').lower()}{'[]' if repeated else ''} | {unit} "
                     f"| {meaning} |")
    lines += ["", "## Load it", "", _loading(files), ""]
    return "\n".join(lines)


def _how_made(p: dict[str, Any]) -> list[str]:
    out = [f"- policy: `{p.get('policy', 'unknown')}`"]
    if p.get("policy_checkpoint_sha256"):
        out.append(f"- policy checkpoint sha256: `{p['policy_checkpoint_sha256']}`")
    for key in ("seed", "command", "imported_from"):
        if p.get(key) not in (None, ""):
            out.append(f"- {key}: `{p[key]}`")
    for key in ("oracle", "counterfactual", "propensity"):
        if isinstance(p.get(key), dict):
            out.append(f"- {key} columns: {p[key]}")
    parts = mixture.parts_of(p)
    if mixture.is_mixture(parts):
        out.append(f"- a mixture of {len(parts)} behaviours (share of the transitions):")
        out += [f"  - `{c.get('policy')}` ε={c.get('epsilon')}: {100 * float(c.get('share', 0)):.1f}% "
                f"({c.get('episodes')} episodes, episode ids {_runs_text(c.get('episode_ids', []))}) from "
                f"`{c.get('source')}`, collected by `{c.get('command') or '-'}`" for c in parts]
    operation = p.get("operation")
    if isinstance(operation, dict):
        args = ", ".join(f"{k}={json.dumps(v)}" for k, v in operation.items() if k not in ("name", "command"))
        out.append(f"- made by `datasets {operation.get('name')}`: {args}")
        if operation.get("command"):
            out.append(f"- command: `{operation['command']}`")
    return out


def _runs_text(runs: list[list[int]], shown: int = 4) -> str:
    """``[start, stop)`` runs as ``0-9, 20-29`` (the first ``shown``, then how many more)."""
    text = ", ".join(f"{a}-{b - 1}" if b - a > 1 else f"{a}" for a, b in runs[:shown])
    return text + (f" and {len(runs) - shown} more runs" if len(runs) > shown else "")


def _statistics(s: dict[str, Any], episodes: dict[str, Any]) -> list[str]:
    out = []
    if episodes.get("episodes"):
        e = episodes
        out += [f"- episode length: mean {e['length_mean']:.1f}, min {e['length_min']}, max "
                f"{e['length_max']} steps",
                f"- episode return: mean {e['return_mean']:.2f} (min {e['return_min']:.2f}, max "
                f"{e['return_max']:.2f})",
                f"- episodes ending in a collision: {e['collision_episodes']} "
                f"({100 * e['collision_episodes'] / e['episodes']:.1f} %), the ego responsible in "
                f"{e['responsible_collision_episodes']}",
                f"- episodes with a shield override: {e['episodes_with_overrides']}",
                f"- traffic vehicles per episode: {e['n_traffic_range'][0]}..{e['n_traffic_range'][1]}; "
                f"seeds {e['seed_range'][0]}..{e['seed_range'][1]}"]
    reward = s.get("reward", {})
    if reward:
        out.append(f"- reward per step: mean {reward['mean']:.3f}, std {reward['std']:.3f}")
    out.append(f"- actions executed (0..7): {s.get('action_counts')}; overrides {s.get('overrides')}, "
               f"collisions {s.get('collisions')}, truncations {s.get('truncations')}")
    if s.get("collision_causes"):
        out.append(f"- collision causes: {s['collision_causes']}")
    return out


def _loading(files: list[str]) -> str:
    shown = json.dumps(files)
    sql = "[" + ", ".join(f"'{f}'" for f in files) + "]"
    return "\n".join([
        "Paths are relative to the dataset directory (the one holding `manifests/`); run from there.", "",
        "```python", "import pandas as pd", f"frame = pd.concat(pd.read_parquet(f) for f in {shown})", "```",
        "",
        "```python", "import duckdb",
        "per_episode = duckdb.sql(\"SELECT episode_id, count(*) AS steps, sum(reward) AS ret FROM \"",
        f"                         \"read_parquet({sql}) GROUP BY episode_id ORDER BY episode_id\").df()",
        "```", "",
        "```python", "import polars as pl", f"frame = pl.concat([pl.read_parquet(f) for f in {shown}])",
        "```", "",
        "With safelane: `DatasetStore(STORE).read_table(ID)`, `.episodes(ID)` (the episode index), "
        f"`safelane datasets export ID --format {'|'.join(f.name for f in FORMATS)}`."])


def croissant_metadata(manifest, files: list[str], url: str, description: str) -> dict[str, Any]:
    """Croissant 1.0 JSON-LD of a version: its files as one FileSet, its columns as one RecordSet.

    Args:
        manifest: the version's manifest.
        files: its data files relative to the dataset directory (where the Croissant file is).
        url: where the version lives (the dataset directory's URI).
        description: one paragraph on what it is.
    """
    name, version = manifest.id.split("@v")
    fields = [{"@type": "cr:Field", "@id": f"transitions/{col}", "name": col,
               "description": COLUMN_DOCS.get(col, ("", ""))[1], "dataType": dtype,
               **({"repeated": True} if repeated else {}),
               "source": {"fileSet": {"@id": "parquet-files"}, "extract": {"column": col}}}
              for col, dtype, repeated in columns_of(manifest.provenance)]
    return {
        "@context": CONTEXT, "@type": "sc:Dataset", "name": f"{name}-v{version}", "description": description,
        "conformsTo": "http://mlcommons.org/croissant/1.0",
        "license": manifest.provenance.get("license", "unspecified"), "url": url,
        "version": f"{version}.0.0", "datePublished": manifest.created_at[:10],
        "citeAs": f"safelane dataset {manifest.id}",
        "distribution": [{"@type": "cr:FileSet", "@id": "parquet-files", "name": "parquet-files",
                          "description": "the version's content-addressed Parquet files",
                          "encodingFormat": "application/x-parquet", "includes": files}],
        "recordSet": [{"@type": "cr:RecordSet", "@id": "transitions", "name": "transitions",
                       "description": "one record per transition", "field": fields}],
    }
