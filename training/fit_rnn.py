"""``fit-rnn`` and ``predictor-report``: train the k-step predictor on a dataset version, report, freeze.

A fit reads one version of the store, builds its episode-aware windows, splits them by episode,
fits the normalization on the training split, trains with Lightning (ModelCheckpoint and
EarlyStopping on the validation loss, CSVLogger), reloads the best checkpoint (as weights only),
scores model and baselines on the test split and writes, in this order, the accuracy report,
``config.json`` and the frozen artifact ``predictor.safetensors``. Every file is written to a temporary
sibling and renamed, so an interrupted fit leaves the previous artifact of the run directory intact.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from safelane.core.definitions import N_ACTIONS, STATE_DIM
from safelane.core.errors import ConfigError, SafelaneError, first_line
from safelane.core.failpoints import crash_point
from safelane.core.fileio import check_directory, sha256_file, write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config, flatten
from safelane.core.rundirs import claim_run_dir
from safelane.datasets.schema import ORACLE_COLUMNS
from safelane.datasets.store import DatasetStore, StoreError, store_root
from safelane.datasets.validate import oracle_value_problems
from safelane.datasets.windows import SequenceWindows
from safelane.predictor.artifact import (
    ArtifactError,
    FrozenPredictor,
    environment_expectations,
    risk_rule_of,
    save_artifact,
)
from safelane.predictor.features import Normalizer
from safelane.predictor.metrics import threshold_for_precision
from safelane.predictor.model import PredictorConfig, StatePredictor
from safelane.predictor.oracle_report import OracleWindows
from safelane.predictor.report import baseline_predictions, build_report, write_report
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.safety_rule import static_margin
from safelane.training.plots import fit_losses
from safelane.training.tensorboard import require_tensorboard

ARTIFACT_NAME = "predictor.safetensors"
"""File name of the frozen predictor inside a fit's run directory."""
ACCELERATORS = ("cpu", "gpu", "cuda", "mps", "auto")
"""Lightning accelerators a fit accepts."""
PREDICT_CHUNK = 8192
"""Windows per forward pass when scoring a whole split."""


@dataclass(frozen=True)
class FitConfig:
    """A fit: data, architecture and training settings (recorded in the artifact's metadata)."""

    dataset: str
    """Dataset version to train on (``NAME`` means its latest version)."""
    cell: Literal["gru", "lstm"] | None = None
    """Recurrent cell; none means gru, or the init-from artifact's."""
    hidden: int | None = None
    """Hidden units per recurrent layer; none means 64, or the init-from artifact's."""
    layers: int | None = None
    """Stacked recurrent layers; none means 1, or the init-from artifact's."""
    history: int = 10
    """History steps h."""
    horizon: int = 5
    """Predicted steps k."""
    max_epochs: int = 10
    """Most training epochs at a constant learning rate (EarlyStopping usually ends sooner)."""
    patience: int = 3
    """Epochs without a better validation loss before stopping."""
    batch_size: int = 512
    """Windows per optimizer step."""
    lr: float = 2e-3
    """Adam learning rate."""
    seed: int = 0
    """Seed of the episode split, the weight initialisation and the batch order."""
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """Train/validation/test fractions of the episodes."""
    init_from: str | None = None
    """An artifact to fine-tune from (its architecture and normalization are kept)."""
    accelerator: Literal["cpu", "gpu", "cuda", "mps", "auto"] = "cpu"
    """Lightning accelerator (``cpu``, ``gpu``, ``cuda``, ``mps``, ``auto``)."""
    strategy: Literal["auto", "ddp"] = "auto"
    """auto: one process; ddp: DistributedDataParallel over devices x num_nodes processes (gloo on CPU,
    NCCL on GPU), the training windows sharded by episode; only rank 0 writes (docs/scale.md)."""
    devices: int = 1
    """Processes (CPU) or GPUs per node; more than 1 needs strategy ddp."""
    num_nodes: int = 1
    """Machines of a ddp fit (each runs the same command; Lightning's MASTER_ADDR/NODE_RANK)."""
    fast_dev_run: bool = False
    """One batch of training and validation only: a smoke test that writes nothing to the run dir."""
    extra_metadata: dict[str, Any] = field(default_factory=dict)
    """Written into the artifact's metadata as well (lineage from ``iterate``)."""
    new_from_episode: int | None = None
    """Fine-tuning on fresh data: episodes with ids >= this are new; older ones are replayed."""
    replay_fraction: float = 0.3
    """With ``new_from_episode``: share of the training windows drawn from the older episodes."""
    risk_head: bool = False
    """Also train a risk head: ``P(rule violation at step j)`` and ``P(violation within k)`` from the
    encoder, on the labels of the true future (docs/predictor.md)."""
    risk_weight: float = 1.0
    """Weight of the risk head's cross-entropy beside the state loss."""
    modes: int = 1
    """Future trajectories K: with K > 1 the head predicts K trajectories with probabilities and gap
    scales (winner-takes-all training); the report adds minADE@K, minFDE@K, brier-minFDE, the miss
    rate and the NLL per step. The point prediction is the most probable trajectory."""
    risk_precision: float = 0.8
    """With a risk head: the precision its flag threshold on ``P(violation within k)`` is chosen for, on
    the validation split (the lowest threshold that reaches it; recorded as ``risk_threshold``)."""
    memory_mb: float | None = None
    """A memory cap, MB: a version whose windows would exceed it in memory is streamed from its row
    groups instead (cache and scored sample within the cap; docs/datasets.md). None: in memory."""

    def __post_init__(self) -> None:
        PredictorConfig(*self.architecture(), self.history, self.horizon, modes=self.modes)
        for name in ("max_epochs", "patience", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.lr <= 1:
            raise ConfigError(f"lr must be in (0, 1], got {self.lr}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.accelerator not in ACCELERATORS:
            raise ConfigError(f"accelerator must be one of {', '.join(ACCELERATORS)}, got "
                              f"{self.accelerator!r}")
        if len(self.split) != 3 or not all(0 <= f <= 1 for f in self.split) \
                or abs(sum(self.split) - 1) > 1e-6:

            raise ConfigError(f"split must be three fractions summing to 1, got {self.split}")
        if self.devices < 1 or self.num_nodes < 1:
            raise ConfigError(f"devices and num_nodes must be >= 1, got {self.devices} and {self.num_nodes}")
        if self.strategy not in ("auto", "ddp"):
            raise ConfigError(f"strategy must be auto or ddp, got {self.strategy!r}")
        if self.strategy == "auto" and (self.devices > 1 or self.num_nodes > 1):
            raise ConfigError("several devices or nodes need strategy ddp (--strategy ddp)")
        if not 0.0 <= self.replay_fraction < 1.0:
            raise ConfigError(f"replay_fraction must be in [0, 1), got {self.replay_fraction}")
        if not 0.0 < self.risk_weight < float("inf"):
            raise ConfigError(f"risk_weight must be > 0, got {self.risk_weight}")
        if not 0.0 < self.risk_precision <= 1.0:
            raise ConfigError(f"risk_precision must be in (0, 1], got {self.risk_precision}")
        if self.memory_mb is not None and not self.memory_mb >= 4:
            raise ConfigError(f"memory_mb must be >= 4, got {self.memory_mb}")

    def architecture(self, parent: PredictorConfig | None = None) -> tuple[str, int, int]:
        """(cell, hidden, layers): the given ones, else ``parent``'s, else gru, 64, 1."""
        base = (parent.cell, parent.hidden, parent.layers) if parent is not None else ("gru", 64, 1)
        return tuple(b if v is None else v for v, b in zip((self.cell, self.hidden, self.layers), base,
                                                            strict=True))  # type: ignore[return-value]


@dataclass
class FitSummary:
    """What a fit produced."""

    artifact: str
    sha256: str
    dataset: str
    cell: str
    epochs: int
    windows: dict[str, int]
    fit_seconds: float
    summary: dict[str, Any]
    risk_threshold: dict[str, Any] | None = None
    """The risk head's flag threshold and what it gave on the validation split (risk heads only)."""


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

    def oracle_windows(self, index: np.ndarray) -> OracleWindows | None:
        """The oracle columns at windows ``index``; None without them or for another horizon."""
        if self.oracle is None or self.oracle["horizon"] != self.windows.horizon:
            return None
        rows = self.windows.last_rows(index)
        future = self.oracle["oracle_mean_future"][rows].reshape(len(rows), self.windows.horizon, -1)
        return OracleWindows(self.oracle["oracle_p_step"][rows], self.oracle["oracle_p_within"][rows],
                             future, int(self.oracle["samples"]))


def load_windows(store: DatasetStore, dataset: str, history: int, horizon: int) -> LoadedData:
    """Read a version and build its windows; bad data ends in one clear error."""
    ident = store.resolve(dataset)
    manifest = store.manifest(ident)
    cols = store.read_arrays(ident, ("episode_id", "state", "next_state", "action"))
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
    highway = HighwayConfig.from_dict(manifest.provenance.get("highway", {}))
    digest = hashlib.sha256(manifest.to_json().encode()).hexdigest()
    return LoadedData(str(ident), digest, windows, highway, _oracle_columns(store, ident, manifest))


def _oracle_columns(store: DatasetStore, ident, manifest) -> dict[str, Any] | None:
    """The oracle columns of a version collected with them (checked), else None."""
    recorded = manifest.provenance.get("oracle")
    if recorded is None:
        return None
    if not (isinstance(recorded, dict) and all(isinstance(recorded.get(k), int) and recorded[k] >= 1
                                               for k in ("samples", "horizon"))):
        raise StoreError(f"{ident}: provenance 'oracle' must hold positive integer samples and horizon")
    cols = store.read_arrays(ident, ORACLE_COLUMNS)
    k = recorded["horizon"]
    if cols["oracle_p_step"].shape[1] != k or cols["oracle_mean_future"].shape[1] != k * STATE_DIM:
        raise StoreError(f"{ident}: oracle columns do not have the recorded horizon {k}")
    problems = oracle_value_problems(*(cols[name] for name in ORACLE_COLUMNS))
    if problems:
        raise StoreError(f"{ident}: oracle columns: {problems[0]}; run `datasets validate`")
    return {**cols, "samples": recorded["samples"], "horizon": k}


def fit_rnn(cfg: FitConfig, store: DatasetStore, run_dir: str | Path, progress: bool = True,
            replace: bool = False, logger: str = "csv") -> FitSummary:
    """Train, report and freeze one predictor (see the module docstring).

    Args:
        cfg: the fit.
        store: the dataset store.
        run_dir: the fit's directory.
        progress: show Lightning's progress bar (a line every few seconds when not on a terminal).
        replace: replace the finished fit ``run_dir`` already holds (refused otherwise).
        logger: ``csv`` (Lightning's CSVLogger in ``logs/``) or ``tensorboard`` (also a
            TensorBoardLogger in ``tensorboard/``).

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
        return _fit(cfg, store, run_dir, progress, write=True, logger=logger)


def _fit(cfg: FitConfig, store: DatasetStore, run_dir: Path, progress: bool, write: bool,
         logger: str = "csv") -> FitSummary:
    import lightning as L
    import torch

    from safelane.predictor.lightning import PredictorModule

    parent = FrozenPredictor.load(cfg.init_from, expect={"history": cfg.history, "horizon": cfg.horizon}) \
        if cfg.init_from else None
    arch = _architecture(cfg, parent)
    cfg = replace(cfg, cell=arch.cell, hidden=arch.hidden, layers=arch.layers)  # recorded resolved
    with _quiet_lightning():
        trainer, best = _trainer(cfg, run_dir, progress, logger)
    from .streamed_fit import should_stream

    if should_stream(store, cfg.dataset, cfg.memory_mb):
        prepared = _prepare_streamed(cfg, store)
    else:
        prepared = _prepare_in_memory(cfg, store)
    data = prepared.data
    if parent is not None:  # the parent's physics base and presence bits must fit this data
        parent.require(environment_expectations(data.highway))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    if parent is not None:
        model = parent.model.train()
    else:
        sample = prepared.normalizer_sample()
        stats = Normalizer.fit(sample.states, sample.targets, data.highway.dt_s, data.highway.sensing_range_m)
        model = StatePredictor(arch, stats, data.highway.sensing_range_m, data.highway.dt_s)
    rule = risk_rule_of(data.highway)
    module = PredictorModule(model, lr=cfg.lr, risk_weight=cfg.risk_weight,
                             risk_rule=(rule["front_time_s"], rule["front_gap_m"]))
    datamodule = prepared.datamodule
    start = time.perf_counter()
    with _quiet_lightning():
        trainer.fit(module, datamodule=datamodule)
    if trainer.interrupted:
        raise KeyboardInterrupt
    fit_seconds = time.perf_counter() - start
    if trainer.global_rank != 0:        # a ddp rank other than 0: rank 0 evaluates and writes
        return FitSummary("", "", data.dataset, arch.cell, int(trainer.current_epoch), prepared.sizes,
                          round(fit_seconds, 2), {})
    crash_point("fit:trained")
    if best is not None and best.best_model_path:
        state = torch.load(best.best_model_path, map_location="cpu", weights_only=True)["state_dict"]
        module.load_state_dict(state)
    score = best.best_model_score if best is not None else trainer.callback_metrics.get("val_loss")
    if score is None or not torch.isfinite(torch.as_tensor(score)) \
            or not all(torch.isfinite(v).all() for v in model.state_dict().values()):

        raise ConfigError(f"the fit on {data.dataset} diverged (non-finite loss or weights); nothing was "
                          "written; lower --lr")
    model.eval()
    frozen = FrozenPredictor(model, {"risk_head": cfg.risk_head})
    test_data, test_index, test_note = prepared.scored("test")
    info = {"dataset": data.dataset, "split": "test" + test_note, "predictor": str(run_dir / ARTIFACT_NAME),
            **prepared.info()}
    report = evaluate_windows(frozen, test_data, test_index, info)
    if not write:
        return FitSummary("", "", data.dataset, arch.cell, int(trainer.current_epoch), prepared.sizes,
                          round(fit_seconds, 2), report["summary"])
    write_report(report, run_dir)
    logged = Path(trainer.loggers[0].log_dir) / "metrics.csv"
    if logged.is_file():
        fit_losses(logged, run_dir / "loss.png")
    meta = {"dataset": data.dataset, "dataset_manifest_sha256": data.manifest_sha256,
            "split_seed": cfg.seed, "split": list(cfg.split), "metrics": report["summary"],
            "fit": {**asdict(cfg), "epochs": trainer.current_epoch, "fit_seconds": round(fit_seconds, 1)},
            "parent_artifact": _parent_ref(parent), **cfg.extra_metadata}
    if cfg.risk_head:
        meta["risk_rule"] = rule
        meta["risk_threshold"] = risk_threshold(frozen, *prepared.scored("val")[:2], cfg.risk_precision)
    write_text_atomic(run_dir / "config.json", _dumps({"fit": asdict(cfg), "dataset": data.dataset,
                                                       "dataset_manifest_sha256": data.manifest_sha256}))
    artifact = save_artifact(run_dir / ARTIFACT_NAME, model, meta)
    return FitSummary(str(artifact), sha256_file(artifact), data.dataset, arch.cell,
                      int(trainer.current_epoch), prepared.sizes, round(fit_seconds, 2), report["summary"],
                      meta.get("risk_threshold"))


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

    @property
    def sizes(self) -> dict[str, int]:
        """Windows of train, val and test."""
        counts = [len(s) if self.stream is None else self.stream.count(s) for s in self.split]
        return {n: int(c) for n, c in zip(("train", "val", "test"), counts, strict=True)}

    def normalizer_sample(self):
        """The first 200,000 training windows (streamed: the first of them the cap holds)."""
        if self.stream is None:
            return self.data.windows.get(self.split[0][:200_000])
        from .streamed_fit import first_training_windows, normalizer_windows

        n = normalizer_windows(self.stream, self.cfg.memory_mb)
        windows = self.stream.materialize(first_training_windows(self.stream, self.split[0], n))
        return windows.get(np.arange(min(len(windows), n)))

    def scored(self, part: str) -> tuple[LoadedData, np.ndarray, str]:
        """The data, window indices and a note of what a report scores of split ``part``."""
        i = ("train", "val", "test").index(part)
        if self.stream is None:
            return self.data, self.split[i], ""
        from .streamed_fit import scored_sample

        sample = scored_sample(self.stream, self.split[i], self.cfg.memory_mb, self.cfg.seed)
        windows = self.stream.materialize(sample.episodes)
        loaded = replace(self.data, windows=windows, oracle=None)
        return loaded, np.arange(len(windows)), f": {sample.note(self.stream.cache_bytes / 1e6)}"

    def info(self) -> dict[str, Any]:
        """What the report records about how the data was read."""
        if self.stream is None:
            return {}
        from .streamed_fit import stream_info

        return {"streamed": stream_info(self.stream, self.cfg.memory_mb)}


def _prepare_in_memory(cfg: FitConfig, store: DatasetStore) -> _Prepared:
    from safelane.predictor.lightning import WindowDataModule

    data = load_windows(store, cfg.dataset, cfg.history, cfg.horizon)
    split = data.windows.split(cfg.split, seed=cfg.seed)
    if cfg.new_from_episode is not None:
        split = replay_mix(data.windows, split, cfg.new_from_episode, cfg.replay_fraction, cfg.seed)
    if min(len(s) for s in split) == 0:
        raise ConfigError(f"{data.dataset}: too few episodes for a train/val/test split "
                          f"({len(np.unique(data.windows.window_episode))} with windows)")
    return _Prepared(cfg, data, split, WindowDataModule(data.windows, split, batch_size=cfg.batch_size,
                                                        seed=cfg.seed))


def _prepare_streamed(cfg: FitConfig, store: DatasetStore) -> _Prepared:
    from safelane.predictor.lightning import StreamDataModule

    from .streamed_fit import highway_of, open_stream

    for name, unsupported in (("strategy ddp", cfg.strategy == "ddp"), ("init_from", cfg.init_from),
                              ("new_from_episode", cfg.new_from_episode is not None)):
        if unsupported:
            raise ConfigError(f"a streamed fit (memory_mb {cfg.memory_mb:g} below the version's in-memory "
                              f"size) does not support {name} yet; raise memory_mb or drop it")
    stream = open_stream(store, cfg.dataset, cfg.history, cfg.horizon, cfg.memory_mb)
    split = stream.split(cfg.split, seed=cfg.seed)
    if min(len(s) for s in split) == 0:
        raise ConfigError(f"{stream.ident}: too few episodes for a train/val/test split "
                          f"({len(stream.episode_id)} with windows)")
    manifest = store.manifest(stream.ident)
    digest = hashlib.sha256(manifest.to_json().encode()).hexdigest()
    data = LoadedData(str(stream.ident), digest, None, highway_of(store, str(stream.ident)))
    datamodule = StreamDataModule(stream, split, batch_size=cfg.batch_size, seed=cfg.seed)
    return _Prepared(cfg, data, split, datamodule, stream)


def risk_threshold(predictor: FrozenPredictor, data: LoadedData, index: np.ndarray, precision: float
                   ) -> dict[str, Any]:
    """The risk head's flag threshold of ``P(violation within k)`` for ``precision`` on windows ``index``.

    ``index`` is the validation split; the record holds the precision and recall it gives there.
    """
    batch = data.windows.get(index)
    labels = (static_margin(batch.targets, data.highway) <= 0).any(axis=1)
    scores = predict_all(predictor, batch.states, batch.actions, risk=True)[1][:, -1]
    return {**threshold_for_precision(labels, scores, precision), "split": "validation"}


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
                          cfg.horizon, cfg.risk_head, cfg.modes)
    if parent is None:
        return own
    theirs = parent.model.config
    for name in ("cell", "hidden", "layers", "risk_head", "modes"):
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
    return build_report(predictions, batch.states, batch.targets, data.highway, info,
                        data.oracle_windows(index), risk, modes, groups=data.windows.window_episode[index],
                        actions=batch.actions)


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

    from .streamed_fit import should_stream

    predictor = FrozenPredictor.load(artifact)
    meta = predictor.metadata
    resolved = str(store.resolve(dataset))
    overlap = training_overlap(store, meta, resolved)
    left_out = np.zeros(0, np.int64) if include_seen else overlap.seen
    unseen = _unseen_note(overlap, include_seen)
    if should_stream(store, dataset, memory_mb):
        data, index, split_name, extra = _streamed_report_data(store, dataset, meta, memory_mb, left_out,
                                                               unseen)
    else:
        data = load_windows(store, dataset, meta["history"], meta["horizon"])
        split_name, extra = _report_split(store, meta, data.dataset, data.manifest_sha256), {}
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


def _report_split(store: DatasetStore, meta: dict[str, Any], dataset: str, manifest_sha256: str) -> str:
    """Which windows a report on ``dataset`` scores: the artifact's test split where it applies, else all."""
    if "split_seed" in meta:
        if meta.get("dataset_manifest_sha256") == manifest_sha256:
            return "test (the version it was trained on)"
        if _same_transitions(store, meta.get("dataset"), dataset):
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


def _streamed_report_data(store: DatasetStore, dataset: str, meta: dict[str, Any], memory_mb: float,
                          left_out: np.ndarray, unseen: str):
    """The in-memory sample a streamed report scores, its index, split note and ``streamed`` record."""
    from .streamed_fit import highway_of, open_stream, scored_sample, stream_info

    stream = open_stream(store, dataset, meta["history"], meta["horizon"], memory_mb)
    ident = str(stream.ident)
    digest = hashlib.sha256(store.manifest(ident).to_json().encode()).hexdigest()
    split_name = _report_split(store, meta, ident, digest)
    episodes = np.setdiff1d(np.unique(stream.episode_id), left_out) if split_name == "all" else \
        stream.split(tuple(meta["split"]), seed=meta["split_seed"])[2]
    if split_name == "all":
        split_name = unseen
    if len(episodes) == 0:
        return None, np.zeros(0, np.int64), split_name, {}
    sample = scored_sample(stream, episodes, memory_mb, seed=int(meta.get("split_seed", 0)))
    windows = stream.materialize(sample.episodes)
    data = LoadedData(ident, digest, windows, highway_of(store, ident))
    return data, np.arange(len(windows)), f"{split_name}: {sample.note(stream.cache_bytes / 1e6)}", \
        {"streamed": stream_info(stream, memory_mb)}


def _same_transitions(store: DatasetStore, trained_on: Any, dataset: str) -> bool:
    """Whether ``dataset`` re-holds the transitions of the version ``trained_on``.

    Equal rows, episodes and statistics: the artifact's recorded split then names the same windows.
    """
    if not isinstance(trained_on, str):
        return False
    try:
        a, b = store.manifest(store.resolve(trained_on)), store.manifest(store.resolve(dataset))
    except SafelaneError:  # a malformed or missing id: not the same transitions
        return False
    return (a.rows, a.episodes, a.statistics) == (b.rows, b.episodes, b.statistics)


def lineage(artifact: str | Path) -> list[dict[str, Any]]:
    """The chain artifact -> parent artifact -> ..., each with its dataset (stops at a missing file)."""
    chain, path, seen = [], Path(artifact), set()
    while path is not None and path.is_file() and str(path.resolve()) not in seen:
        seen.add(str(path.resolve()))
        try:
            meta = FrozenPredictor.load(path).metadata
        except ArtifactError:
            break
        chain.append({"artifact": str(path), "dataset": meta.get("dataset")})
        parent = meta.get("parent_artifact")
        path = Path(parent["path"]) if parent else None
    return chain


def _dumps(obj: Any) -> str:
    import json

    return json.dumps(obj, indent=2, default=str) + "\n"


@dataclass(frozen=True)
class FitOptions:
    """Options of ``safelane fit-rnn``."""

    fit: FitConfig = flatten()
    """The fit."""
    run_dir: Path
    """Run directory (created if needed; a fast-dev-run writes nothing to it)."""
    replace: bool = False
    """Replace the fitted predictor the run directory already holds (refused otherwise)."""
    store: str | None = None
    """Dataset store root (default $SAFELANE_STORE or ./data)."""
    logger: Literal["csv", "tensorboard"] = "csv"
    """Training logs: csv (RUN_DIR/logs/) or tensorboard (also RUN_DIR/tensorboard/; needs the tensorboard
    extra)."""


def run_command(options: FitOptions, session: Session) -> FitSummary:
    """``safelane fit-rnn``: fit, and write the effective options as ``config.yaml``."""
    summary = fit_rnn(options.fit, DatasetStore(store_root(options.store)), options.run_dir,
                      progress=session.progress, replace=options.replace, logger=options.logger)
    if summary.artifact:
        write_text_atomic(options.run_dir / OPTIONS_FILE, dump_config(options))
    return summary


def render(summary: FitSummary, options: FitOptions) -> str:
    """The fit in a few lines: windows, epochs, test ADE and AUPRC against the physics baselines."""
    if options.fit.fast_dev_run:
        return (f"smoke test passed on {summary.dataset}: one batch of training and validation; "
                "nothing was written")
    if not summary.artifact:
        return f"ddp: this rank trained its share of {summary.dataset}; rank 0 evaluates and writes"
    s = summary.summary
    return "\n".join([
        f"fitted {summary.cell} on {summary.dataset} ({summary.windows['train']:,} training windows) "
        f"in {summary.epochs} epoch(s), {summary.fit_seconds:.0f} s",
        f"  test ADE: model {s['model_ade_m']:.3f} m, constant velocity "
        f"{s['constant_velocity_ade_m']:.3f} m, persistence {s['persistence_ade_m']:.3f} m",
        f"  violation-within-k AUPRC: model {s['model_auprc_within_k']:.3f}, constant velocity "
        f"{s['constant_velocity_auprc_within_k']:.3f}, persistence {s['persistence_auprc_within_k']:.3f}",
        *([f"  risk head: AUPRC {s['model_risk_auprc_within_k']:.3f}, ECE {s['model_risk_ece_within_k']:.4f}"]
          if "model_risk_auprc_within_k" in s else []),
        *([_threshold_line(summary.risk_threshold)] if summary.risk_threshold else []),
        *([f"  K = {s['modes']} trajectories: minADE@K {s['model_min_ade_k_m']:.3f} m, minFDE@K "
           f"{s['model_min_fde_k_m']:.3f} m, brier-minFDE {s['model_brier_min_fde_m']:.3f} m, miss rate "
           f"{s['model_miss_rate_k']:.3f}"] if "modes" in s else []),
        *([f"  the oracle's AUPRC (the limit): {s['oracle_auprc_within_k']:.3f}; share of the gap from "
           "persistence closed: " + ", ".join(f"{n} {s[f'{n}_gap_closed_within_k']:.1%}" for n in
                                            ("model", "model_risk") if f"{n}_gap_closed_within_k" in s)]
          if "oracle_auprc_within_k" in s else []),
        _versus_line(s["model_vs_constant_velocity"]),
        f"artifact: {summary.artifact}  report: {options.run_dir}/report.md"])


def _versus_line(vs: dict[str, Any]) -> str:
    """Model vs constant velocity, each difference with its paired episode-bootstrap interval."""
    ade, auprc = vs["ade"], vs["auprc_within_k"]
    return (f"  vs constant velocity (95 % episode bootstrap): ADE {ade['difference']:+.3f} m "
            f"[{ade['ci95'][0]:+.3f}, {ade['ci95'][1]:+.3f}] {ade['verdict']}; AUPRC "
            f"{auprc['difference']:+.3f} [{auprc['ci95'][0]:+.3f}, {auprc['ci95'][1]:+.3f}] "
            f"{auprc['verdict']}")


def _threshold_line(t: dict[str, Any]) -> str:
    if t["threshold"] is None:
        return (f"  risk flag threshold: none reaches precision {t['precision_target']:.2f} on the "
                "validation split (train-agent --learned-signal risk then needs --risk-threshold)")
    return (f"  risk flag threshold {t['threshold']:.4f}: precision {t['precision']:.3f}, recall "
            f"{t['recall']:.3f} on the validation split (target precision {t['precision_target']:.2f})")


COMMAND = Command(
    config=FitOptions, run=run_command, render=render,
    description="Train the k-step predictor (history h of states and actions -> the next k states) on a "
                "dataset version with Lightning: episode-aware windows split by episode, normalization "
                "from the training split, ModelCheckpoint and EarlyStopping on the validation loss, "
                "CSVLogger. Writes RUN_DIR/config.json, config.yaml (these options), logs/, checkpoints/, "
                "the accuracy report (report.json, report.md, figures as PNG and PDF: model vs "
                "persistence, constant velocity and IDM on the test split, verdicts from paired "
                "episode-bootstrap intervals), loss.png (training and validation loss) and the frozen "
                "artifact RUN_DIR/predictor.safetensors (replaced only when the fit finishes). "
                "--logger tensorboard adds RUN_DIR/tensorboard/.",
)
"""``safelane fit-rnn``."""
