"""The registry of export and import formats: the one place a format is declared.

Each :class:`Format` names its writer (and reader, where a file can be published back), the extra that
installs what it imports, what it writes to (a file or a directory), its help line and the sentence
printed after an export. ``safelane datasets export --format`` takes its choices and help from
:data:`FORMATS`, the dataset card lists them, and the table in docs/datasets.md is written from it
(``make docs``). Nothing here imports the writers: a module is imported only when its format runs.

A writer is ``write(store, version, out, episodes) -> (dataset_id, count)``: ``version`` is NAME or
NAME@vN, ``episodes`` a list of ids or None for all; it writes beside ``out`` and renames into place,
so a failed export leaves nothing there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from safelane.core.errors import ConfigError
from safelane.core.suggest import did_you_mean

COST_DEFINITIONS: dict[str, str] = {
    "rule+collision": "1 on a step that violates the paper's rule or collides (max of cost and collision)",
    "rule": "the simulator's per-step cost (the store's cost column: 1 for a rule violation by default)",
    "collision": "1 on a step that ends in a collision",
}
"""What an export's ``costs`` may be (``datasets export --costs``), the first the default."""
DEFAULT_COSTS = next(iter(COST_DEFINITIONS))
"""The cost an export writes unless told: rule violations or collisions."""


@dataclass(frozen=True)
class Format:
    """One export (and maybe import) format."""

    name: str
    """``--format`` NAME."""
    writer: str
    """``module:function`` that writes a version (module docstring)."""
    target: Literal["file", "directory"]
    """What ``--out`` names."""
    counted: str
    """What the writer's count counts (``episodes``, ``transitions``, ``steps``)."""
    help: str
    """One line for ``--help``, the card and the docs."""
    written: str
    """The sentence after an export (``{dataset_id}``, ``{count}``, ``{out}`` filled)."""
    needs: tuple[str, ...] = ()
    """Modules it imports that are not always installed."""
    extra: str | None = None
    """The ``safelane[EXTRA]`` that installs ``needs``."""
    reader: str | None = None
    """``module:function`` that publishes a file back as a version (None: export only)."""
    costs: bool = False
    """Whether the writer takes ``costs=`` (``datasets export --costs``: the safe-RL cost it writes)."""


FORMATS: tuple[Format, ...] = (
    Format("minari", "safelane.datasets.exports:export_minari", "directory", "episodes",
           "a Minari dataset under OUT (load it with MINARI_DATASETS_PATH=OUT)",
           "wrote Minari dataset {dataset_id} ({count} episodes) under {out}; load it with "
           "MINARI_DATASETS_PATH={out} and minari.load_dataset('{dataset_id}')",
           needs=("minari", "h5py"), extra="offline", costs=True),
    Format("d4rl-hdf5", "safelane.datasets.exports:export_d4rl", "file", "transitions",
           "one HDF5 file with D4RL's keys and DSRL's costs (the safe-offline layout DSRL and OSRL load)",
           "wrote {count} transitions of {dataset_id} to {out} (D4RL keys, DSRL costs)",
           needs=("h5py",), extra="offline", costs=True),
    Format("mcap", "safelane.datasets.mcap_versions:export_mcap_version", "file", "steps",
           "an MCAP file for Foxglove (export-mcap adds a predictor's futures and a layout)",
           "wrote {count} steps of {dataset_id} to {out}",
           reader="safelane.datasets.mcap_versions:import_mcap_version"),
    Format("flat", "safelane.datasets.flat:export_flat", "file", "rows",
           "one plain Parquet file of the version's rows (the store's schema, physical states)",
           "wrote {count} rows of {dataset_id} to {out}"),
)
"""Every format, in the order help and docs list them."""


def format_names() -> str:
    """The formats as ``--help`` lists them.

    >>> format_names()
    'minari, d4rl-hdf5, mcap, flat'
    """
    return ", ".join(f.name for f in FORMATS)


def format_named(name: str) -> Format:
    """The registered format ``name``; ConfigError (with a "did you mean") otherwise."""
    for found in FORMATS:
        if found.name == name:
            return found
    raise ConfigError(f"unknown format {name!r} (choose {format_names()})"
                      f"{did_you_mean(name, [f.name for f in FORMATS])}")


def markdown_table() -> str:
    """The docs' table of formats (docs/datasets.md, between its ``formats`` markers)."""
    rows = [f"| `{f.name}` | {f.help} | {f.target} | {f.extra or '-'} | "
            f"{'yes' if f.reader else 'no'} |" for f in FORMATS]
    head = ["| format | what it writes | `--out` | extra | import |", "|---|---|---|---|---|"]
    return "\n".join([*head, *rows])
