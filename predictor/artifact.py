"""The frozen predictor artifact: one ``.safetensors`` file plus its recorded sha256.

The file holds the weights and normalization tensors and, in the safetensors header, a JSON metadata
string (format version, architecture, feature and action names, h, k, dt, dataset id and manifest
hash, metrics summary, package versions). ``<file>.sha256`` beside it records the file's hash.
:meth:`FrozenPredictor.load` verifies that hash, validates the metadata strictly and reads tensors with
the safetensors parser only: nothing is ever unpickled, so a pickle payload under any name is
refused before it can run.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from safelane.core.definitions import ACTION_NAMES, FEATURE_NAMES
from safelane.core.rundirs import settle_for_reading

from .artifact_meta import (  # noqa: F401 - ArtifactError and environment_expectations are imported from here
    FORMAT_VERSION,
    METADATA_KEY,
    ArtifactError,
    RecordedThresholds,
    _require,
    _validate,
    check_windows,
    environment_expectations,
    metadata_from_json,
    replace_with_sidecar,
    risk_rule_of,
    sidecar_text,
    verified_digest,
)
from .model import PredictorConfig, StatePredictor
from .normalizer import Normalizer

COMPILED_MAX_BATCH: Final = 8
"""Largest batch predicted by the compiled small-batch kernels rather than by torch."""


def save_artifact(path: str | os.PathLike, model: StatePredictor, extra: dict[str, Any]) -> Path:
    """Freeze ``model`` into ``path`` so that a kill at any point leaves the old or the new one loadable.

    The sidecar first records both the old and the new digest, then the file is renamed into place,
    then the sidecar is rewritten with the new digest only. Non-finite weights are refused.
    """
    path = Path(path)
    data, _ = artifact_bytes(model, extra, path.name)
    replace_with_sidecar(path, lambda tmp: Path(tmp).write_bytes(data))
    return path


def artifact_bytes(model: StatePredictor, extra: dict[str, Any], name: str = "predictor.safetensors"
                   ) -> tuple[bytes, str]:
    """The artifact file of ``model`` with metadata ``extra``, and its sha256 (non-finite weights refused)."""
    from safetensors.torch import save

    if not all(torch.isfinite(v).all() for v in model.state_dict().values()):
        raise ArtifactError(f"refusing to freeze {name}: the model has NaN or infinite weights")
    cfg = model.config
    meta = {"format_version": FORMAT_VERSION, "cell": cfg.cell, "hidden": cfg.hidden,
            "layers": cfg.layers, "history": cfg.history, "horizon": cfg.horizon,
            "risk_head": cfg.risk_head, "modes": cfg.modes, "per_action_risk": cfg.per_action_risk,
            "feature_names": list(FEATURE_NAMES),
            "action_names": list(ACTION_NAMES),
            "sensing_range_m": model.sensing_range_m, "dt_s": model.dt_s,
            "package_versions": {"torch": torch.__version__, "numpy": np.__version__}, **extra}
    tensors = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    data = save(tensors, metadata={METADATA_KEY: json.dumps(meta)})
    return data, hashlib.sha256(data).hexdigest()


class FrozenPredictor(RecordedThresholds):
    """A loaded, validated predictor for batched inference."""

    def __init__(self, model: StatePredictor, metadata: dict[str, Any], path: Path | None = None,
                 sha256: str | None = None) -> None:
        from .fast import CompiledPredictor

        self.model = model.eval()
        self.metadata = metadata
        self.path = path
        """The file it was loaded from (None for an in-memory model)."""
        self.sha256 = sha256
        """The file's verified sha256 (None for an in-memory model)."""
        self.compiled = CompiledPredictor(self.model)

    @classmethod
    def load(cls, path: str | os.PathLike, expect: dict[str, Any] | None = None) -> FrozenPredictor:
        """Verify, validate and load an artifact.

        Args:
            path: the ``.safetensors`` file (its ``.sha256`` sidecar must sit beside it).
            expect: metadata values the caller's environment requires (for example ``history``,
                ``horizon``, ``dt_s``); any difference is an error naming the field.
        """
        path = Path(path)
        settle_for_reading(path.parent)     # a fit-rnn --replace a kill left half done (core.commits)
        meta, tensors, digest = _read_verified(path)
        _validate(meta, path)
        _require(meta, path, expect or {})
        cfg = PredictorConfig(meta["cell"], meta["hidden"], meta["layers"], meta["history"], meta["horizon"],
                              meta.get("risk_head", False), meta.get("modes", 1),
                              meta.get("per_action_risk", False))
        _check_tensors(tensors, cfg, meta, path)
        stats = Normalizer(*(tensors[k].numpy() for k in ("state_mean", "state_std", "delta_std")))
        model = StatePredictor(cfg, stats, meta["sensing_range_m"], meta["dt_s"])
        try:
            model.load_state_dict(tensors, strict=True)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0:2]
            raise ArtifactError(f"{path}: tensors do not fit the recorded architecture ({' '.join(first)})") \
                from None
        return cls(model, meta, path, digest)

    @property
    def has_risk_head(self) -> bool:
        """Whether the artifact also predicts violation probabilities."""
        return self.model.risk_head is not None

    @property
    def has_action_risk(self) -> bool:
        """Whether the artifact scores every candidate action at once (``fit-rnn --per-action-risk``)."""
        return self.model.action_risk_head is not None

    def predict_action_risk(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, 8)``: each candidate's ``P(violation or collision within k)`` for the windows' histories.

        One forward pass; the windows' last action (the candidate's place) is not looked at.
        """
        if not self.has_action_risk:
            raise ArtifactError(f"{self.path or 'this predictor'} has no per-action risk head (fit with "
                                "--per-action-risk)")
        self._check_windows(states, actions)
        with torch.inference_mode():
            logits = self.model.action_risk_logits(*_tensors(states, actions))
        return torch.sigmoid(logits).numpy()

    def predict_risk(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, k + 1)``: ``P(violation at step 1..k)`` then ``P(violation within k)`` (risk head).

        Small batches run compiled, as :meth:`predict` does.
        """
        return self.predict_with_risk(states, actions)[1]

    def predict_with_risk(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` and :meth:`predict_risk` of the same windows from one encoding."""
        if not self.has_risk_head:
            raise ArtifactError(f"{self.path or 'this predictor'} has no risk head (fit with --risk-head)")
        self._check_windows(states, actions)
        if len(states) <= COMPILED_MAX_BATCH:
            return self.compiled.predict_with_risk(states, actions)
        states_t, actions_t = _tensors(states, actions)
        with torch.inference_mode():
            code = self.model.encode(states_t, actions_t)
            pred = self.model.denormalize(states_t, self.model.deltas_from(code))
            risk = torch.sigmoid(self.model.risk_logits(code))
        return pred.numpy(), risk.numpy()

    def predict(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, k, 20)`` predicted physical states for ``states (n, h, 20)`` and ``actions (n, h)``.

        Up to :data:`COMPILED_MAX_BATCH` windows run in the compiled kernels of
        :mod:`safelane.predictor.fast`; larger batches run the torch model under inference mode.
        Windows of another history length than the artifact's are refused.
        """
        self._check_windows(states, actions)
        if len(states) <= COMPILED_MAX_BATCH:
            return self.compiled.predict(states, actions)
        with torch.inference_mode():
            out = self.model(*_tensors(states, actions))
        return out.numpy()

    @property
    def modes(self) -> int:
        """Future trajectories K the artifact predicts (1: a point prediction only)."""
        return self.model.config.modes

    def predict_modes(self, states: np.ndarray, actions: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every trajectory of a ``fit-rnn --modes K`` artifact (K > 1).

        Returns the trajectories ``(n, K, k, 20)``, their probabilities ``(n, K)`` and the Laplace
        scales of their gap features ``(n, K, k, 6)`` [m].
        """
        if self.modes == 1:
            raise ArtifactError(f"{self.path or 'this predictor'} predicts one trajectory (fit with --modes)")
        self._check_windows(states, actions)
        with torch.inference_mode():
            out = self.model.modes(*_tensors(states, actions))
        return tuple(t.numpy() for t in out)  # type: ignore[return-value]

    def _check_windows(self, states: np.ndarray, actions: np.ndarray) -> None:
        check_windows(states, actions, self.model.config.history)

    def require(self, expect: dict[str, Any]) -> None:
        """Refuse (ArtifactError naming the field) unless the metadata holds every value of ``expect``."""
        _require(self.metadata, self.path, expect)


def load_predictor(path: str | os.PathLike) -> FrozenPredictor:
    """A frozen predictor (``fit-rnn``'s ``predictor.safetensors``), verified against its sidecar."""
    return FrozenPredictor.load(path)


def _tensors(states: np.ndarray, actions: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    return (torch.as_tensor(np.asarray(states, dtype=np.float32)),
            torch.as_tensor(np.asarray(actions, dtype=np.int64)))


def _read_verified(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor], str]:
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise ArtifactError(f"predictor artifact {path} does not exist")
    if path.suffix != ".safetensors":
        frozen = path.parent.parent / "predictor.safetensors" if path.suffix == ".ckpt" else None
        hint = f" (this fit's is {frozen})" if frozen is not None and frozen.is_file() else ""
        raise ArtifactError(f"{path} is not a frozen predictor: pass the predictor.safetensors that fit-rnn "
                            f"writes{hint}; a Lightning .ckpt is never loaded (it may hold code)")
    digest = verified_digest(path)
    try:
        with safe_open(str(path), framework="pt") as fh:
            header = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise ArtifactError(f"{path} is not a safetensors predictor artifact ({exc})") from None
    if METADATA_KEY not in header:
        raise ArtifactError(f"{path} has no safelane predictor metadata")
    meta = metadata_from_json(header[METADATA_KEY], path)
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise ArtifactError(f"{path}: tensor {name!r} has NaN or infinite values (corrupt or diverged "
                                "fit)")

    return meta, tensors, digest


FIXED_BUFFERS: Final = ("dx_index", "dv_index", "step_s")
"""Buffers the architecture alone determines (feature positions, horizon times): an artifact's must
equal them exactly."""
POSITIVE_BUFFERS: Final = ("state_std", "delta_std")
"""Normalization scales: divided by, so each entry must be finite and > 0."""


def _check_tensors(tensors: dict[str, torch.Tensor], cfg: PredictorConfig, meta: dict[str, Any],
                   path: Path) -> None:
    """Refuse tensors that do not make the recorded architecture, before any inference.

    Names, dtypes and shapes must be those of a freshly built model of the metadata's architecture,
    the fixed buffers must equal that model's, and the normalization scales must be positive. (The
    sidecar only proves the file is the one that was written; this proves it is a predictor.)
    """
    n = len(FEATURE_NAMES)
    placeholder = Normalizer(np.zeros(n, np.float32), np.ones(n, np.float32),
                             np.ones((cfg.horizon, n), np.float32))
    want = StatePredictor(cfg, placeholder, meta["sensing_range_m"], meta["dt_s"]).state_dict()
    missing, extra = sorted(set(want) - set(tensors)), sorted(set(tensors) - set(want))
    if missing or extra:
        what = f"lacks tensor {missing[0]!r}" if missing else \
            f"has a tensor {extra[0]!r} the architecture lacks"
        raise ArtifactError(f"{path} {what} ({cfg.cell}, hidden {cfg.hidden}, {cfg.layers} layer(s))")
    for name, ref in want.items():
        got = tensors[name]
        if got.dtype != ref.dtype or tuple(got.shape) != tuple(ref.shape):
            raise ArtifactError(f"{path}: tensor {name!r} is {str(got.dtype).removeprefix('torch.')} "
                                f"{tuple(got.shape)}; the architecture needs "
                                f"{str(ref.dtype).removeprefix('torch.')} {tuple(ref.shape)}")
    for name in FIXED_BUFFERS:
        if not torch.equal(tensors[name], want[name]):
            raise ArtifactError(f"{path}: tensor {name!r} differs from the feature positions and horizon "
                                "times the architecture fixes (edited or corrupt)")
    for name in POSITIVE_BUFFERS:
        if not bool((tensors[name] > 0).all()):
            raise ArtifactError(f"{path}: normalization scale {name!r} has entries <= 0 (predictions "
                                "would be NaN or infinite)")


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
