"""Score a frozen predictor: batched predictions, the horizon report of windows, the risk threshold.

:func:`predictor_report` scores an artifact on any dataset version (the ``predictor-report`` command).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.definitions import N_ACTIONS
from safelane.core.errors import ConfigError, SafelaneError
from safelane.core.rundirs import claim_run_dir
from safelane.datasets.store import DatasetStore, Version
from safelane.predictor.artifact import (
    FrozenPredictor,
    environment_expectations,
    lineage,
)
from safelane.predictor.data import LoadedData, load_windows
from safelane.predictor.metrics import average_precision, soft_average_precision, threshold_for_precision
from safelane.predictor.report import baseline_predictions, build_report, write_report
from safelane.rl.highway.safety_rule import static_margin

PREDICT_CHUNK = 8192
"""Windows per forward pass when scoring a whole split."""


def risk_threshold(predictor: FrozenPredictor, data: LoadedData, index: np.ndarray, precision: float
                   ) -> dict[str, Any]:
    """The risk head's flag threshold of ``P(violation within k)`` for ``precision`` on windows ``index``.

    ``index`` is the validation split; the record holds the precision and recall it gives there.
    """
    batch = data.windows.get(index)
    labels = (static_margin(batch.targets, data.highway) <= 0).any(axis=1)
    scores = predict_all(predictor, batch.states, batch.actions, risk=True)[1][:, -1]
    return {**threshold_for_precision(labels, scores, precision), "split": "validation"}


def per_action_record(predictor: FrozenPredictor, data: LoadedData, split: tuple[np.ndarray, ...],
                      precision: float, test: dict[str, Any]) -> dict[str, Any]:
    """What an artifact records of its per-action head: its labels, its threshold, its test scores.

    The threshold is the risk head's rule applied to the executed action: the lowest ``τ`` whose
    flags of ``P(executed action)`` reach ``precision`` against its outcome (the rule failed in one of
    the k true future states) on the validation windows. ``test`` is :func:`candidate_scores` of the
    test windows (the fit's report has them already).
    """
    labelled = 0
    if data.counterfactual is not None:
        labelled = int((~np.isnan(data.action_labels()[split[0]]).all(axis=1)).sum())
    val = _executed_scores(predictor, data, split[1])
    record = {**threshold_for_precision(val["outcome"], val["executed"], precision), "split": "validation",
              "rule": f"the lowest threshold whose flags of the executed action reach precision {precision} "
                      "against its outcome on the validation windows"}
    out = {"labels": "counterfactual" if labelled else "executed", "labelled_train_windows": labelled,
           "train_windows": int(len(split[0])), "threshold_record": record,
           "test": {"executed_auprc": test["executed_auprc"], "outcome_rate": test["outcome_rate"]}}
    if data.counterfactual is not None:
        out["test"] |= {"counterfactual_auprc": test["counterfactual_auprc"],
                        "counterfactual_windows": test["labelled_windows"]}
        out["counterfactual"] = data.counterfactual_provenance
    return out


def _executed_scores(predictor: FrozenPredictor, data: LoadedData, index: np.ndarray
                     ) -> dict[str, np.ndarray]:
    """Every candidate's per-action risk, the executed action's, and its outcome, on windows ``index``."""
    batch = data.windows.get(index)
    risks = in_chunks(lambda s, a: (predictor.predict_action_risk(s, a),), batch.states, batch.actions)[0]
    executed = batch.actions[:, -1].astype(np.int64)
    return {"all": risks, "executed": risks[np.arange(len(risks)), executed],
            "outcome": (static_margin(batch.targets, data.highway) <= 0).any(axis=1)}


def predict_all(predictor: FrozenPredictor, states: np.ndarray, actions: np.ndarray, risk: bool = False):
    """Predictions for many windows, in chunks of :data:`PREDICT_CHUNK`.

    States ``(n, k, 20)``; with ``risk``, the pair of them and the risk head's ``(n, k + 1)``
    probabilities, both from one encoding of each window.
    """
    if risk:
        return in_chunks(predictor.predict_with_risk, states, actions)
    return in_chunks(lambda s, a: (predictor.predict(s, a),), states, actions)[0]


def predict_modes_all(predictor: FrozenPredictor, states: np.ndarray, actions: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`FrozenPredictor.predict_modes` for many windows, in chunks of :data:`PREDICT_CHUNK`."""
    return in_chunks(predictor.predict_modes, states, actions)  # type: ignore[return-value]


def in_chunks(call, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, ...]:
    """``call(states, actions)`` (which returns a tuple of arrays) over chunks, each output concatenated."""
    parts = [call(states[i:i + PREDICT_CHUNK], actions[i:i + PREDICT_CHUNK])
             for i in range(0, max(len(states), 1), PREDICT_CHUNK)]
    return tuple(np.concatenate(outputs) for outputs in zip(*parts, strict=True))


def evaluate_windows(predictor: FrozenPredictor, data: LoadedData, index: np.ndarray,
                     info: dict[str, Any]) -> dict[str, Any]:
    """The accuracy report of ``predictor`` and both baselines on the windows ``index`` of ``data``."""
    batch = data.windows.get(index)
    if predictor.has_risk_head:
        model, risk = predict_all(predictor, batch.states, batch.actions, risk=True)
    else:
        model, risk = predict_all(predictor, batch.states, batch.actions), None
    predictions = {"model": model,
                   **baseline_predictions(batch.states, batch.targets.shape[1], data.highway, batch.actions)}
    modes = predict_modes_all(predictor, batch.states, batch.actions) if predictor.modes > 1 else None
    note = data.oracle_note()
    if note:
        info = {**info, "oracle_note": note}
    report = build_report(predictions, batch.states, batch.targets, data.highway, info,
                          data.oracle_windows(index), risk, modes, groups=data.windows.window_episode[index],
                          actions=batch.actions)
    candidates = candidate_scores(predictor, data, index)
    if candidates:
        report["candidates"] = candidates
        report["summary"].update({f"candidates_{k}": v for k, v in candidates.items()
                                  if k in ("executed_auprc", "counterfactual_auprc")})
    return report


def candidate_scores(predictor: FrozenPredictor, data: LoadedData, index: np.ndarray) -> dict[str, Any]:
    """How the artifact ranks the 8 candidates of windows ``index`` (empty without a way to score them).

    The per-action head scores them in one pass; a risk head scores each as the window's last action.
    ``executed_auprc``: the executed action's risk against its outcome, ``outcome_rate`` how often the
    rule failed within k (a per-action head only);
    ``counterfactual_auprc``: every candidate of the labelled windows against the version's
    counterfactual labels (:func:`~safelane.predictor.metrics.soft_average_precision`).
    """
    out: dict[str, Any] = {}
    if predictor.has_action_risk:
        scored = _executed_scores(predictor, data, index)
        out = {"head": "per-action", "outcome_rate": float(np.mean(scored["outcome"])),
               "executed_auprc": average_precision(scored["outcome"], scored["executed"])}
        every = scored["all"]
    elif predictor.has_risk_head and data.counterfactual is not None:
        batch = data.windows.get(index)
        every = np.stack([predict_all(predictor, batch.states, _with_last(batch.actions, a), risk=True)[1]
                          [:, -1] for a in range(N_ACTIONS)], axis=1)
        out = {"head": "risk head, each candidate as the window's last action"}
    else:
        return {}
    if data.counterfactual is not None:
        labels = data.action_labels()[index]
        known = ~np.isnan(labels).all(axis=1)
        out["counterfactual_auprc"] = soft_average_precision(labels[known].ravel(), every[known].ravel())
        out["labelled_windows"] = int(known.sum())
    return out


def _with_last(actions: np.ndarray, action: int) -> np.ndarray:
    out = actions.copy()
    out[:, -1] = action
    return out


def predictor_report(artifact: str | Path, store: DatasetStore, dataset: str,
                     out_dir: str | Path | None = None, memory_mb: float | None = None,
                     include_seen: bool = False) -> tuple[dict[str, Any], Path]:
    """Score an existing artifact on any dataset version and write the report.

    On the very version it was trained on (same manifest hash), or on a re-collection of its
    transitions (e.g. with oracle columns: same rows, episodes and statistics as that version, found
    in the same store), only the recorded test split is used, so the figures stay honest; on any
    other version, every episode the artifact did not train or validate on counts (:mod:`safelane.
    predictor.overlap` finds those it did, in any version derived from its training data), or every
    episode with ``include_seen``. With ``memory_mb`` below the version's in-memory size, the
    windows are streamed from its row groups and a seeded sample of whole episodes within the cap is
    scored (:mod:`.streamed_fit`).
    """
    from safelane.predictor.overlap import training_overlap
    from safelane.predictor.streamed_fit import should_stream

    predictor = FrozenPredictor.load(artifact)
    meta = predictor.metadata
    version = store.version(dataset)   # resolved once: every read below gets the version itself
    resolved = str(version)
    overlap = training_overlap(store, meta, version)
    left_out = np.zeros(0, np.int64) if include_seen else overlap.seen
    unseen = _unseen_note(overlap, include_seen)
    if should_stream(store, version, memory_mb):
        data, index, split_name, extra = _streamed_report_data(store, version, meta, memory_mb, left_out,
                                                               unseen)
    else:
        data = load_windows(store, version, meta["history"], meta["horizon"])
        split_name, extra = _report_split(store, meta, version), {}
        index = np.flatnonzero(~np.isin(data.windows.window_episode, left_out)) if split_name == "all" else \
            data.windows.split(tuple(meta["split"]), seed=meta["split_seed"])[2]
    if split_name == "all":
        split_name = unseen
    if len(index) == 0 and len(left_out):
        raise ConfigError(f"every episode of {resolved} with a window is one {artifact} was trained or "
                          f"validated on (from {overlap.trained_on}); pass --include-seen to score them "
                          "anyway")
    predictor.require(environment_expectations(data.highway))
    info = {"dataset": data.dataset, "split": split_name, "predictor": str(artifact),
            "lineage": lineage(artifact), "training_overlap": overlap.record(), **extra}
    report = evaluate_windows(predictor, data, index, info)
    name = data.dataset.replace("@", "-")
    out = Path(out_dir) if out_dir is not None else Path(artifact).parent / f"report-{name}"
    with claim_run_dir(out, "predictor-report", "out"):
        write_report(report, out)
    return report, out


def _report_split(store: DatasetStore, meta: dict[str, Any], version: Version) -> str:
    """Which windows a report on ``version`` scores: the artifact's test split where it applies, else all."""
    if "split_seed" in meta:
        if meta.get("dataset_manifest_sha256") == version.manifest.digest():
            return "test (the version it was trained on)"
        if _same_transitions(store, meta.get("dataset"), version):
            return f"test (the transitions of {meta['dataset']} it was trained on)"
    return "all"


def _unseen_note(overlap, include_seen: bool) -> str:
    """The report's ``split`` for a version other than the artifact's own."""
    if not overlap.known:
        return f"all (the artifact's training data {overlap.trained_on} is not in this store: its overlap " \
               "with these episodes is unknown)"
    if not len(overlap.seen):
        return "all"  # none of them is one it trained or validated on (report.json's training_overlap)
    if include_seen:
        return f"all, including {len(overlap.seen)} of {overlap.episodes} episodes the artifact trained or " \
               "validated on (--include-seen)"
    return f"unseen: {overlap.episodes - len(overlap.seen)} of {overlap.episodes} episodes (the " \
           f"{len(overlap.seen)} the artifact trained or validated on, from {overlap.trained_on}, left out)"


def _streamed_report_data(store: DatasetStore, version: Version, meta: dict[str, Any], memory_mb: float,
                          left_out: np.ndarray, unseen: str):
    """The in-memory sample a streamed report scores, its index, split note and ``streamed`` record."""
    from safelane.predictor.streamed_fit import open_stream, scored_sample, stream_info

    stream = open_stream(store, version, meta["history"], meta["horizon"], memory_mb)
    ident = str(version)
    split_name = _report_split(store, meta, version)
    episodes = np.setdiff1d(np.unique(stream.episode_id), left_out) if split_name == "all" else \
        stream.split(tuple(meta["split"]), seed=meta["split_seed"])[2]
    if split_name == "all":
        split_name = unseen
    if len(episodes) == 0:
        return None, np.zeros(0, np.int64), split_name, {}
    sample = scored_sample(stream, episodes, memory_mb, seed=int(meta.get("split_seed", 0)))
    windows = stream.materialize(sample.episodes)
    data = LoadedData(ident, version.manifest.digest(), windows, version.manifest.highway())
    return data, np.arange(len(windows)), f"{split_name}: {sample.note(stream.cache_bytes / 1e6)}", \
        {"streamed": stream_info(stream, memory_mb)}


def _same_transitions(store: DatasetStore, trained_on: Any, dataset: Version) -> bool:
    """Whether ``dataset`` re-holds the transitions of the version ``trained_on``.

    Equal rows, episodes and statistics: the artifact's recorded split then names the same windows.
    """
    if not isinstance(trained_on, str):
        return False
    try:
        a, b = store.manifest(trained_on), dataset.manifest
    except SafelaneError:  # a malformed or missing id: not the same transitions
        return False
    return (a.rows, a.episodes, a.statistics) == (b.rows, b.episodes, b.statistics)
