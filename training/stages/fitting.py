"""Fit the k-step predictor on a dataset version, report it and freeze it.

A fit reads one version of the store, builds its episode-aware windows, splits them by episode,
fits the normalization on the training split, trains with Lightning (ModelCheckpoint and
EarlyStopping on the validation loss, CSVLogger), reloads the best checkpoint (as weights only),
scores model and baselines on the test split and writes the accuracy report, ``config.json`` and the
frozen artifact ``predictor.safetensors`` as one commit (:mod:`safelane.core.commits`): an interrupted
fit leaves the previous fit's files of the run directory, or all of the new ones.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.commits import StagedCommit
from safelane.core.errors import ConfigError, first_line
from safelane.core.failpoints import crash_point
from safelane.core.fileio import check_directory, replace_atomically, sha256_file, write_text_atomic
from safelane.core.options import OPTIONS_FILE
from safelane.core.rundirs import claim_run_dir
from safelane.datasets.store import DatasetStore, Version
from safelane.datasets.windows import SequenceWindows
from safelane.predictor.artifact import (
    ArtifactError,
    FrozenPredictor,
    artifact_bytes,
    environment_expectations,
    risk_rule_of,
    sidecar_text,
)
from safelane.predictor.config import PredictorConfig
from safelane.predictor.data import LoadedData, load_windows
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer
from safelane.predictor.report import write_report
from safelane.predictor.scoring import evaluate_windows, per_action_record, risk_threshold
from safelane.training.reports.plots import fit_losses
from safelane.training.runtime.configs import ARTIFACT_NAME, FitConfig
from safelane.training.runtime.records import FitSummary
from safelane.training.runtime.tensorboard import require_tensorboard


def fit_rnn(cfg: FitConfig, store: DatasetStore, run_dir: str | Path, progress: bool = True,
            replace: bool = False, logger: str = "csv", options: str | None = None) -> FitSummary:
    """Train, report and freeze one predictor (see the module docstring).

    Args:
        cfg: the fit.
        store: the dataset store.
        run_dir: the fit's directory.
        progress: show Lightning's progress bar (a line every few seconds when not on a terminal).
        replace: replace the finished fit ``run_dir`` already holds (refused otherwise).
        logger: ``csv`` (Lightning's CSVLogger in ``logs/``) or ``tensorboard`` (also a
            TensorBoardLogger in ``tensorboard/``).
        options: the command's effective options (YAML), written as ``config.yaml`` in the same commit
            as the fit's other files (None: a fit from Python leaves ``config.yaml`` as it is).

    A ``fast_dev_run`` trains one batch in a temporary directory and writes nothing to ``run_dir``.
    """
    run_dir = check_directory(run_dir, "run directory")
    if (run_dir / ARTIFACT_NAME).exists() and not replace and not cfg.fast_dev_run:
        raise ConfigError(f"{run_dir} already holds a fitted predictor; pick a new run_dir or pass "
                          "replace (--replace) to overwrite it")
    if cfg.fast_dev_run:
        with tempfile.TemporaryDirectory(prefix="safelane-smoke-") as scratch:
            return _fit(cfg, store, Path(scratch), progress, write=False, logger=logger)
    # The processes of a ddp fit all run this command; rank 0 holds the directory and writes in it.
    secondary = os.environ.get("LOCAL_RANK", "0") != "0" or os.environ.get("NODE_RANK", "0") != "0"
    with contextlib.nullcontext(run_dir) if secondary else claim_run_dir(run_dir, "fit-rnn"):
        return _fit(cfg, store, run_dir, progress, write=True, logger=logger, options=options)


def _fit(cfg: FitConfig, store: DatasetStore, run_dir: Path, progress: bool, write: bool,
         logger: str = "csv", options: str | None = None) -> FitSummary:
    """Build, train, score and (with ``write``) freeze: the steps of a fit, in order."""
    parent = FrozenPredictor.load(cfg.init_from, expect={"history": cfg.history, "horizon": cfg.horizon}) \
        if cfg.init_from else None
    arch = _architecture(cfg, parent)
    cfg = replace(cfg, cell=arch.cell, hidden=arch.hidden, layers=arch.layers)  # recorded resolved
    with _quiet_lightning():
        trainer, best = _trainer(cfg, run_dir, progress, logger)
    prepared = _prepare(cfg, store)
    model, module = _build(cfg, arch, prepared, parent)
    fit_seconds = _train(trainer, module, prepared)

    def summary(metrics: dict[str, Any], artifact: Path | None = None,
                threshold: dict[str, Any] | None = None) -> FitSummary:
        note = prepared.data.oracle_note()
        return FitSummary(artifact=str(artifact or ""), sha256=sha256_file(artifact) if artifact else "",
                          dataset=prepared.data.dataset, cell=arch.cell, epochs=int(trainer.current_epoch),
                          windows=prepared.sizes, fit_seconds=round(fit_seconds, 2), summary=metrics,
                          risk_threshold=threshold, notes=(note,) if note else ())

    if trainer.global_rank != 0:        # a ddp rank other than 0: rank 0 evaluates and writes
        return summary({})
    crash_point("fit:trained")
    frozen = _best(trainer, best, module, model, prepared.data.dataset, cfg.risk_head)
    report = _score(frozen, prepared, run_dir)
    if not write:
        return summary(report["summary"])
    meta = _freeze(cfg, run_dir, trainer, prepared, frozen, report, parent, fit_seconds, options)
    return summary(report["summary"], run_dir / ARTIFACT_NAME, meta.get("risk_threshold"))


def _prepare(cfg: FitConfig, store: DatasetStore) -> _Prepared:
    """The fit's data, its version resolved once: in memory, or streamed under ``memory_mb``."""
    from safelane.predictor.streamed_fit import should_stream

    version = store.version(cfg.dataset)
    if cfg.val_dataset is not None:
        return _prepare_given_splits(cfg, store, version)
    if should_stream(store, version, cfg.memory_mb):
        return _prepare_streamed(cfg, store, version)
    return _prepare_in_memory(cfg, store, version)


def _prepare_given_splits(cfg: FitConfig, store: DatasetStore, version: Version) -> _Prepared:
    """Train, validation and test windows from three versions (``--val-dataset``, ``--test-dataset``)."""
    from safelane.predictor.lightning import WindowDataModule
    from safelane.predictor.overlap import check_shared_windows, check_split_versions

    if cfg.memory_mb is not None:
        raise ConfigError("a fit on given splits (val_dataset, test_dataset) holds them in memory; "
                          "drop memory_mb")
    if cfg.per_action_risk:
        raise ConfigError("per_action_risk trains on one version split by episode; drop val_dataset and "
                          "test_dataset (or fit the per-action head on the merged version)")
    versions = {"train": version, "val": store.version(cfg.val_dataset),
                "test": store.version(cfg.test_dataset)}
    check_split_versions(store, versions)
    parts = [load_windows(store, v, cfg.history, cfg.horizon) for v in versions.values()]
    check_shared_windows({part: p.windows for part, p in zip(versions, parts, strict=True)},
                         {part: str(v.ident) for part, v in versions.items()})
    windows = SequenceWindows.concat([p.windows for p in parts])
    ends = np.cumsum([len(p.windows) for p in parts])
    split = tuple(np.arange(a, b) for a, b in zip((0, *ends[:-1]), ends, strict=True))
    data = LoadedData(parts[0].dataset, parts[0].manifest_sha256, windows, parts[0].highway,
                      _joined_oracle(parts))
    given = {part: str(v.ident) for part, v in versions.items()}
    return _Prepared(cfg, data, split, WindowDataModule(windows, split, batch_size=cfg.batch_size,
                                                        seed=cfg.seed), given=given)


def _joined_oracle(parts: list[LoadedData]) -> dict[str, Any] | None:
    """The oracle columns of several versions back to back, where all have them for one horizon."""
    oracles = [p.oracle for p in parts]
    if any(o is None for o in oracles) or len({(o["horizon"], o["samples"]) for o in oracles}) != 1:
        return None
    return {**oracles[0], **{k: np.concatenate([o[k] for o in oracles]) for k, v in oracles[0].items()
                             if isinstance(v, np.ndarray)}}


def _build(cfg: FitConfig, arch: PredictorConfig, prepared: _Prepared, parent: FrozenPredictor | None):
    """The model (the parent's, or a new one normalized on the training windows) and its Lightning module."""
    import lightning as L

    from safelane.predictor.lightning import PredictorModule

    highway = prepared.data.highway
    if parent is not None:  # the parent's physics base and presence bits must fit this data
        parent.require(environment_expectations(highway))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    if parent is not None:
        model = parent.model.train()
    else:
        sample = prepared.normalizer_sample()
        stats = Normalizer.fit(sample.states, sample.targets, highway.dt_s, highway.sensing_range_m)
        model = StatePredictor(arch, stats, highway.sensing_range_m, highway.dt_s)
    rule = risk_rule_of(highway)
    module = PredictorModule(model, lr=cfg.lr, risk_weight=cfg.risk_weight,
                             risk_rule=(rule["front_time_s"], rule["front_gap_m"]))
    return model, module


def _train(trainer, module, prepared: _Prepared) -> float:
    """Lightning's fit; its wall seconds (Ctrl-C ends the command as an interrupt)."""
    start = time.perf_counter()
    with _quiet_lightning():
        trainer.fit(module, datamodule=prepared.datamodule)
    if trainer.interrupted:
        raise KeyboardInterrupt
    return time.perf_counter() - start


def _best(trainer, best, module, model, dataset: str, risk_head: bool) -> FrozenPredictor:
    """The best checkpoint's weights (as weights only), refused if the fit diverged."""
    import torch

    if best is not None and best.best_model_path:
        state = torch.load(best.best_model_path, map_location="cpu", weights_only=True)["state_dict"]
        module.load_state_dict(state)
    score = best.best_model_score if best is not None else trainer.callback_metrics.get("val_loss")
    if score is None or not torch.isfinite(torch.as_tensor(score)) \
            or not all(torch.isfinite(v).all() for v in model.state_dict().values()):
        raise ConfigError(f"the fit on {dataset} diverged (non-finite loss or weights); nothing was "
                          "written; lower --lr")
    model.eval()
    return FrozenPredictor(model, {"risk_head": risk_head})


def _score(frozen: FrozenPredictor, prepared: _Prepared, run_dir: Path) -> dict[str, Any]:
    """The horizon report of the model and the baselines on the test split."""
    test_data, test_index, test_note = prepared.scored("test")
    split = f"all of {prepared.given['test']} (the test version)" if prepared.given else "test" + test_note
    info = {"dataset": prepared.given["test"] if prepared.given else prepared.data.dataset, "split": split,
            "predictor": str(run_dir / ARTIFACT_NAME), **prepared.info()}
    return evaluate_windows(frozen, test_data, test_index, info)


FIT_FIGURES = ("error_vs_horizon", "pr_curve", "feature_errors", "trajectories", "test_data", "reliability",
               "loss")
"""The figures a fit may write (each as NAME.png and NAME.pdf)."""
FIT_FILES = ("report.json", "report.md", "config.json", OPTIONS_FILE,
             *(f"{name}.{kind}" for name in FIT_FIGURES for kind in ("png", "pdf")))
"""What a fit writes into its run directory beside the artifact: a previous fit's file that the new
one does not write is removed when the new one commits."""
STAGED_SIDECARS = ("sidecar-both", "sidecar-new")
"""The artifact's sidecar, staged twice: naming both digests (before the rename), then the new one."""


def _freeze(cfg: FitConfig, run_dir: Path, trainer, prepared: _Prepared, frozen: FrozenPredictor,
            report: dict[str, Any], parent: FrozenPredictor | None, fit_seconds: float,
            options: str | None = None) -> dict[str, Any]:
    """Write the report, the loss figure, config.json and the artifact as one commit; returns its metadata.

    Everything is written into a stage first and committed together (:mod:`safelane.core.commits`): a
    ``--replace`` killed anywhere leaves the old fit's files or the new fit's, never a report of one
    beside the artifact of the other. The artifact goes last, behind a sidecar naming both digests.
    """
    data = prepared.data
    split = {"split_datasets": prepared.given} if prepared.given else \
        {"split_seed": cfg.seed, "split": list(cfg.split)}
    meta = {"dataset": data.dataset, "dataset_manifest_sha256": data.manifest_sha256,
            **split, "metrics": report["summary"],
            "fit": {**asdict(cfg), "epochs": trainer.current_epoch, "fit_seconds": round(fit_seconds, 1)},
            "parent_artifact": _parent_ref(parent), **cfg.extra_metadata}
    if cfg.risk_head or cfg.per_action_risk:
        meta["risk_rule"] = risk_rule_of(data.highway)
    if cfg.risk_head:
        meta["risk_threshold"] = risk_threshold(frozen, *prepared.scored("val")[:2], cfg.risk_precision)
    if cfg.per_action_risk:
        meta["per_action"] = per_action_record(frozen, prepared.data, prepared.split, cfg.risk_precision,
                                               report["candidates"])
    with StagedCommit(run_dir) as stage:
        write_report(report, stage.stage)
        logged = Path(trainer.loggers[0].log_dir) / "metrics.csv"
        if logged.is_file():
            fit_losses(logged, stage.path("loss.png"), fit_loss_label(cfg))
        write_text_atomic(stage.path("config.json"), _dumps({
            "fit": asdict(cfg), "dataset": data.dataset, "dataset_manifest_sha256": data.manifest_sha256}))
        if options is not None:
            write_text_atomic(stage.path(OPTIONS_FILE), options)
        target = run_dir / ARTIFACT_NAME
        blob, digest = artifact_bytes(frozen.model, meta, ARTIFACT_NAME)
        write_text_atomic(stage.path("sidecar-both"), sidecar_text(target, digest))
        replace_atomically(stage.path(ARTIFACT_NAME), lambda tmp: Path(tmp).write_bytes(blob))
        write_text_atomic(stage.path("sidecar-new"), f"{digest}  {ARTIFACT_NAME}\n")
        sidecar = f"{ARTIFACT_NAME}.sha256"
        written = sorted(p.name for p in stage.stage.iterdir()
                         if p.is_file() and p.name not in (ARTIFACT_NAME, *STAGED_SIDECARS))
        stale = [n for n in FIT_FILES if n not in written and (options is not None or n != OPTIONS_FILE)]
        stage.commit([(name, name) for name in written] + [(None, name) for name in stale] +
                     [("sidecar-both", sidecar), (ARTIFACT_NAME, ARTIFACT_NAME), ("sidecar-new", sidecar)])
    return meta


def fit_loss_label(cfg: FitConfig) -> str:
    """What the fit's loss sums, for the loss figure's axis."""
    parts = ["smooth L1 of normalized residuals" if cfg.modes == 1 else
             f"best of {cfg.modes} trajectories' smooth L1 + mode cross-entropy + scale NLL"]
    weight = f"{cfg.risk_weight:g} × " if cfg.risk_weight != 1 else ""
    if cfg.per_action_risk:
        parts.append(f"{weight}per-action risk BCE")
    if cfg.risk_head:
        parts.append(f"{weight}risk BCE")
    return " + ".join(parts)


@dataclass
class _Prepared:
    """A fit's data: in memory (``split`` holds window indices) or streamed (``split`` holds episodes)."""

    cfg: FitConfig
    data: LoadedData
    """The version; streamed, without windows (:meth:`scored` gives those of a sample)."""
    split: tuple[np.ndarray, np.ndarray, np.ndarray]
    datamodule: Any
    stream: Any = None
    """The :class:`~safelane.datasets.streaming.StreamingWindows` of a streamed fit."""
    given: dict[str, str] | None = None
    """The train, val and test versions of a fit on given splits (None: ``data`` is split)."""

    @property
    def sizes(self) -> dict[str, int]:
        """Windows of train, val and test."""
        counts = [len(s) if self.stream is None else self.stream.count(s) for s in self.split]
        return {n: int(c) for n, c in zip(("train", "val", "test"), counts, strict=True)}

    def normalizer_sample(self):
        """The first 200,000 training windows (streamed: the first of them the cap holds)."""
        if self.stream is None:
            return self.data.windows.get(self.split[0][:200_000])
        from safelane.predictor.streamed_fit import first_training_windows, normalizer_windows

        n = normalizer_windows(self.stream, self.cfg.memory_mb)
        windows = self.stream.materialize(first_training_windows(self.stream, self.split[0], n))
        return windows.get(np.arange(min(len(windows), n)))

    def scored(self, part: str) -> tuple[LoadedData, np.ndarray, str]:
        """The data, window indices and a note of what a report scores of split ``part``."""
        i = ("train", "val", "test").index(part)
        if self.stream is None:
            return self.data, self.split[i], ""
        from safelane.predictor.streamed_fit import scored_sample

        sample = scored_sample(self.stream, self.split[i], self.cfg.memory_mb, self.cfg.seed)
        windows = self.stream.materialize(sample.episodes)
        loaded = replace(self.data, windows=windows, oracle=None)
        return loaded, np.arange(len(windows)), f": {sample.note(self.stream.cache_bytes / 1e6)}"

    def info(self) -> dict[str, Any]:
        """What the report records about how the data was read."""
        if self.stream is None:
            return {}
        from safelane.predictor.streamed_fit import stream_info

        return {"streamed": stream_info(self.stream, self.cfg.memory_mb)}


def _prepare_in_memory(cfg: FitConfig, store: DatasetStore, version: Version) -> _Prepared:
    from safelane.predictor.lightning import WindowDataModule

    data = load_windows(store, version, cfg.history, cfg.horizon)
    split = data.windows.split(cfg.split, seed=cfg.seed)
    if cfg.new_from_episode is not None:
        split = replay_mix(data.windows, split, cfg.new_from_episode, cfg.replay_fraction, cfg.seed)
    if min(len(s) for s in split) == 0:
        raise ConfigError(f"{data.dataset}: too few episodes for a train/val/test split "
                          f"({len(np.unique(data.windows.window_episode))} with windows)")
    labels = data.action_labels() if cfg.per_action_risk else None
    return _Prepared(cfg, data, split, WindowDataModule(data.windows, split, batch_size=cfg.batch_size,
                                                        seed=cfg.seed, action_labels=labels))


def _prepare_streamed(cfg: FitConfig, store: DatasetStore, version: Version) -> _Prepared:
    from safelane.predictor.lightning import StreamDataModule
    from safelane.predictor.streamed_fit import open_stream

    for name, unsupported in (("strategy ddp", cfg.strategy == "ddp"), ("init_from", cfg.init_from),
                              ("new_from_episode", cfg.new_from_episode is not None),
                              ("per_action_risk", cfg.per_action_risk)):
        if unsupported:
            raise ConfigError(f"a streamed fit (memory_mb {cfg.memory_mb:g} below the version's in-memory "
                              f"size) does not support {name} yet; raise memory_mb or drop it")
    stream = open_stream(store, version, cfg.history, cfg.horizon, cfg.memory_mb)
    split = stream.split(cfg.split, seed=cfg.seed)
    if min(len(s) for s in split) == 0:
        raise ConfigError(f"{stream.ident}: too few episodes for a train/val/test split "
                          f"({len(stream.episode_id)} with windows)")
    data = LoadedData(str(version.ident), version.manifest.digest(), None, version.manifest.highway())
    datamodule = StreamDataModule(stream, split, batch_size=cfg.batch_size, seed=cfg.seed)
    return _Prepared(cfg, data, split, datamodule, stream)


def replay_mix(windows: SequenceWindows, split: tuple[np.ndarray, ...], new_from: int, fraction: float,
               seed: int) -> tuple[np.ndarray, ...]:
    """Keep every window of the new episodes and a seeded sample of older ones.

    In each split part the older windows make up ``fraction`` of the result (fewer if there are not
    enough), so a fine-tune learns the newest policy's data without forgetting the earlier one.
    """
    rng = np.random.default_rng(seed)
    out = []
    for part in split:
        new = part[windows.window_episode[part] >= new_from]
        old = part[windows.window_episode[part] < new_from]
        want = int(round(len(new) * fraction / (1.0 - fraction)))
        keep = rng.choice(old, size=min(want, len(old)), replace=False) if len(old) else old
        out.append(np.sort(np.concatenate([new, keep])))
    return tuple(out)


def _architecture(cfg: FitConfig, parent: FrozenPredictor | None) -> PredictorConfig:
    own = PredictorConfig(*cfg.architecture(parent.model.config if parent else None), cfg.history,
                          cfg.horizon, cfg.risk_head, cfg.modes, cfg.per_action_risk)
    if parent is None:
        return own
    theirs = parent.model.config
    for name in ("cell", "hidden", "layers", "risk_head", "modes", "per_action_risk"):
        if getattr(own, name) != getattr(theirs, name):
            raise ArtifactError(f"init_from {cfg.init_from} has {name} {getattr(theirs, name)!r} but the "
                                f"fit asks for {getattr(own, name)!r}")
    return theirs


def _parent_ref(parent: FrozenPredictor | None) -> dict[str, Any] | None:
    if parent is None:
        return None
    return {"path": str(parent.path), "sha256": parent.sha256, "dataset": parent.metadata.get("dataset")}


def _loggers(run_dir: Path, logger: str) -> list:
    """Lightning's CSVLogger in ``logs/`` (always), and a TensorBoardLogger in ``tensorboard/`` if asked."""
    from lightning.pytorch.loggers import CSVLogger

    loggers = [CSVLogger(run_dir, name="logs")]
    if logger == "tensorboard":
        require_tensorboard()
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(run_dir, name="tensorboard", default_hp_metric=False))
    return loggers


def _trainer(cfg: FitConfig, run_dir: Path, progress: bool, logger: str = "csv"):
    import lightning as L
    from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint

    from safelane.predictor.lightning import LineProgressCallback

    best = None if cfg.fast_dev_run else ModelCheckpoint(
        dirpath=run_dir / "checkpoints", filename="best", monitor="val_loss", mode="min", save_top_k=1,
        enable_version_counter=False)
    callbacks = [] if best is None else [best, EarlyStopping(monitor="val_loss", mode="min",
                                                             patience=cfg.patience)]
    bar = progress and sys.stderr.isatty()
    if progress and not bar:  # not a terminal: a line every few seconds instead of a bar
        callbacks.append(LineProgressCallback())
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    strategy = "auto"
    if cfg.strategy == "ddp":
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(process_group_backend="gloo" if cfg.accelerator == "cpu" else None)
    try:
        trainer = L.Trainer(
            max_epochs=cfg.max_epochs, accelerator=cfg.accelerator, devices=cfg.devices,
            num_nodes=cfg.num_nodes, strategy=strategy, deterministic=True,
            callbacks=callbacks, logger=_loggers(run_dir, logger), fast_dev_run=cfg.fast_dev_run,
            enable_progress_bar=bar, enable_model_summary=False, num_sanity_val_steps=0,
            log_every_n_steps=50)
    except MisconfigurationException as exc:

        raise ConfigError(f"accelerator {cfg.accelerator}: {first_line(exc)}") from None
    return trainer, best


class _quiet_lightning:
    """Silence Lightning's banner lines (GPU available, tips) for the duration of a fit."""

    def __enter__(self):
        import lightning  # noqa: F401 - first: importing it configures these loggers, after which we quiet them

        self.loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric")]
        self.levels = [lg.level for lg in self.loggers]
        for lg in self.loggers:
            lg.setLevel(logging.WARNING)
        self.warnings = warnings.catch_warnings()
        self.warnings.__enter__()
        warnings.filterwarnings("ignore", message=".*does not have many workers.*")
        for pattern in ("LitLogger", "exists and is not empty", "LeafSpec", "logging interval"):
            warnings.filterwarnings("ignore", message=f".*{pattern}.*")
        return self

    def __exit__(self, *exc):
        self.warnings.__exit__(*exc)
        for lg, level in zip(self.loggers, self.levels, strict=True):
            lg.setLevel(level)


def _dumps(obj: Any) -> str:
    import json

    return json.dumps(obj, indent=2, default=str) + "\n"
