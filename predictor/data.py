"""A dataset version as the predictor's windows: read once, checked, with its highway and oracle columns."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from safelane.core.definitions import N_ACTIONS, STATE_DIM
from safelane.core.errors import ConfigError
from safelane.datasets.errors import StoreError
from safelane.datasets.schema import ORACLE_COLUMNS
from safelane.datasets.store import DatasetStore, Version
from safelane.datasets.validate import oracle_value_problems
from safelane.datasets.windows import SequenceWindows
from safelane.predictor.oracle_report import OracleWindows
from safelane.rl.highway.config import HighwayConfig


@dataclass
class LoadedData:
    """A dataset version as windows, with what is needed to cite and interpret it."""

    dataset: str
    manifest_sha256: str
    windows: SequenceWindows | None
    """Every window in memory; None for a streamed version (its windows are read on demand)."""
    highway: HighwayConfig
    oracle: dict[str, Any] | None = None
    """The version's oracle columns by transition row, with its ``samples`` and ``horizon``, if any."""
    counterfactual: np.ndarray | None = None
    """``(rows, 8)`` the version's ``cf_risk`` by transition row (NaN: not labelled), if it has them."""
    counterfactual_provenance: dict[str, Any] | None = None
    """What the version's manifest records of those labels."""

    def action_labels(self) -> np.ndarray:
        """``(windows, 8)`` float32 per-action labels of every window (its last step's), NaN where none."""
        if self.counterfactual is None:
            return np.full((len(self.windows), N_ACTIONS), np.nan, dtype=np.float32)
        return self.counterfactual[self.windows.last_rows(np.arange(len(self.windows)))].astype(np.float32)

    def oracle_note(self) -> str | None:
        """Why a version with oracle columns has no oracle row for these windows.

        None where it has one, has no oracle columns, or holds no windows in memory.
        """
        if self.oracle is None or self.windows is None or self.oracle["horizon"] == self.windows.horizon:
            return None
        return (f"no oracle row: the version's oracle columns are for a horizon of {self.oracle['horizon']} "
                f"steps, these windows predict {self.windows.horizon} (fit with --horizon "
                f"{self.oracle['horizon']}, or collect with --oracle-horizon {self.windows.horizon})")

    def oracle_windows(self, index: np.ndarray) -> OracleWindows | None:
        """The oracle columns at windows ``index``; None without them or for another horizon."""
        if self.oracle is None or self.oracle["horizon"] != self.windows.horizon:
            return None
        rows = self.windows.last_rows(index)
        future = self.oracle["oracle_mean_future"][rows].reshape(len(rows), self.windows.horizon, -1)
        return OracleWindows(self.oracle["oracle_p_step"][rows], self.oracle["oracle_p_within"][rows],
                             future, int(self.oracle["samples"]))


def load_windows(store: DatasetStore, dataset: str | Version, history: int, horizon: int) -> LoadedData:
    """Read a version and build its windows; bad data ends in one clear error."""
    version = store.version(dataset)
    ident, manifest = version.ident, version.manifest
    cols = store.read_arrays(version, ("episode_id", "state", "next_state", "action"))
    for name in ("state", "next_state"):
        bad = ~np.isfinite(cols[name]).all(axis=1)
        if bad.any():
            raise StoreError(f"{ident}: {int(bad.sum())} row(s) with NaN or infinite {name} "
                             f"(first at row {int(np.flatnonzero(bad)[0])}); re-collect or repair the data")
    actions = cols["action"]
    if len(actions) and (actions.min() < 0 or actions.max() >= N_ACTIONS):
        raise StoreError(f"{ident}: actions outside 0..{N_ACTIONS - 1}")
    if len(actions) == 0:
        raise StoreError(f"{ident} holds no transitions")
    try:
        windows = SequenceWindows.build(cols["episode_id"], cols["state"], cols["next_state"], actions,
                                        history, horizon)
    except ConfigError as exc:
        raise ConfigError(f"{ident}: {exc} (longest episode has "
                          f"{int(np.bincount(cols['episode_id'] - cols['episode_id'].min()).max())} steps)"
                          ) from None
    counterfactual = manifest.provenance.get("counterfactual")
    labels = store.read_arrays(version, ("cf_risk",))["cf_risk"] if counterfactual is not None else None
    if labels is not None and len(labels) != len(actions):
        raise StoreError(f"{ident}: cf_risk has {len(labels)} rows, the version {len(actions)}")
    return LoadedData(str(ident), manifest.digest(), windows, manifest.highway(),
                      _oracle_columns(store, version), labels, counterfactual)


def _oracle_columns(store: DatasetStore, version: Version) -> dict[str, Any] | None:
    """The oracle columns of a version collected with them (checked), else None."""
    ident = version.ident
    recorded = version.manifest.provenance.get("oracle")
    if recorded is None:
        return None
    if not (isinstance(recorded, dict) and all(isinstance(recorded.get(k), int) and recorded[k] >= 1
                                               for k in ("samples", "horizon"))):
        raise StoreError(f"{ident}: provenance 'oracle' must hold positive integer samples and horizon")
    cols = store.read_arrays(version, ORACLE_COLUMNS)
    k = recorded["horizon"]
    if cols["oracle_p_step"].shape[1] != k or cols["oracle_mean_future"].shape[1] != k * STATE_DIM:
        raise StoreError(f"{ident}: oracle columns do not have the recorded horizon {k}")
    problems = oracle_value_problems(*(cols[name] for name in ORACLE_COLUMNS))
    if problems:
        raise StoreError(f"{ident}: oracle columns: {problems[0]}; run `datasets validate`")
    return {**cols, "samples": recorded["samples"], "horizon": k}
