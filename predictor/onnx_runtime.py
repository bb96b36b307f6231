"""A predictor's ONNX export, run by onnxruntime: the frozen artifact's interface without torch.

:class:`OnnxPredictor` loads an ``export-predictor`` file, verifies it against its ``.sha256`` sidecar,
validates the artifact metadata it carries with the artifact's own checks (:mod:`.artifact_meta`) and
answers :meth:`predict`, :meth:`predict_risk` and :meth:`predict_action_risk` as
:class:`~.artifact.FrozenPredictor` does, so ``risk:PATH.onnx`` and ``margin:PATH.onnx`` are risk
sources like their artifacts. This module imports numpy and onnxruntime only (no torch): a runtime that
deploys the predictor needs nothing else. An ONNX file is a graph of operators, never code.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Final

import numpy as np

from safelane.core.definitions import FEATURE_NAMES, N_ACTIONS

from .artifact_meta import (
    METADATA_KEY,
    ArtifactError,
    RecordedThresholds,
    _require,
    _validate,
    check_windows,
    metadata_from_json,
    verified_digest,
)

OUTPUTS: Final = ("prediction", "risk", "action_risk")
"""The graph's outputs, in order (``risk`` and ``action_risk`` where the artifact has those heads)."""
SOURCE_KEY: Final = "safelane.source_sha256"
"""Metadata key of the exported artifact's sha256."""
PARITY_TOLERANCE: Final = {"prediction": 1e-3, "risk": 1e-5, "action_risk": 1e-5}
"""Largest absolute difference an export may show from its artifact on the same windows: metres or m/s
for the states, probability for the heads (float32 in both; measured differences are far smaller)."""


def outputs_for(risk_head: bool, per_action: bool) -> tuple[str, ...]:
    """The outputs an export has: ``prediction``, then ``risk`` and ``action_risk`` where the heads exist."""
    return tuple(name for name, there in zip(OUTPUTS, (True, risk_head, per_action), strict=True) if there)


class OnnxPredictor(RecordedThresholds):
    """An ``export-predictor`` ONNX file for batched inference with onnxruntime.

    Args:
        session: the onnxruntime session.
        metadata: the exported artifact's metadata.
        path: the file.
        sha256: its verified sha256 (None for a file opened without its sidecar).
    """

    def __init__(self, session: Any, metadata: dict[str, Any], path: Path, sha256: str | None) -> None:
        self.session, self.metadata, self.path, self.sha256 = session, metadata, path, sha256
        self.outputs = tuple(o.name for o in session.get_outputs())
        self.source_sha256 = session.get_modelmeta().custom_metadata_map.get(SOURCE_KEY)
        """The sha256 of the artifact it was exported from."""

    @classmethod
    def load(cls, path: str | os.PathLike, expect: dict[str, Any] | None = None) -> OnnxPredictor:
        """Verify the file against its sidecar, validate its metadata and open it.

        Args:
            path: the ``.onnx`` file (its ``.sha256`` sidecar must sit beside it).
            expect: metadata values the caller's environment requires (as for an artifact).
        """
        path = Path(path)
        if not path.is_file():
            raise ArtifactError(f"ONNX predictor {path} does not exist")
        opened = cls.open(path, verified_digest(path))
        _require(opened.metadata, path, expect or {})
        return opened

    @classmethod
    def open(cls, path: str | os.PathLike, sha256: str | None = None) -> OnnxPredictor:
        """Open ``path`` and validate its metadata, without the sidecar check (:meth:`load` does both)."""
        try:
            import onnxruntime as ort
        except ImportError:  # pragma: no cover - the onnx extra is installed by make
            raise ArtifactError("running an ONNX predictor needs onnxruntime: pip install 'safelane[onnx]'") \
                from None
        path = Path(path)
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(os.environ.get("OMP_NUM_THREADS", "0") or 0)
        options.log_severity_level = 3
        try:
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types for a bad file
            raise ArtifactError(f"{path} is not an ONNX model onnxruntime can run "
                                f"({str(exc).strip().splitlines()[0][:200]})") from None
        raw = session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if raw is None:
            raise ArtifactError(f"{path} has no safelane predictor metadata (not an export-predictor file)")
        meta = metadata_from_json(raw, path)
        _validate(meta, path)
        made = cls(session, meta, path, sha256)
        want = outputs_for(bool(meta.get("risk_head")), bool(meta.get("per_action_risk")))
        if made.outputs != want or [i.name for i in session.get_inputs()] != ["states", "actions"]:
            raise ArtifactError(f"{path}: the graph's inputs and outputs are not those of its metadata "
                                f"(outputs {list(made.outputs)}, the artifact's {list(want)})")
        return made

    @property
    def has_risk_head(self) -> bool:
        """Whether the export predicts violation probabilities (``risk``)."""
        return "risk" in self.outputs

    @property
    def has_action_risk(self) -> bool:
        """Whether the export scores every candidate action at once (``action_risk``)."""
        return "action_risk" in self.outputs

    def run(self, states: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Every output for ``states (n, h, 20)`` and ``actions (n, h)``, by name."""
        check_windows(states, actions, int(self.metadata["history"]))
        if len(states) == 0:
            k = int(self.metadata["horizon"])
            shapes = {"prediction": (0, k, len(FEATURE_NAMES)), "risk": (0, k + 1),
                      "action_risk": (0, N_ACTIONS)}
            return {name: np.zeros(shapes[name], np.float32) for name in self.outputs}
        feed = {"states": np.ascontiguousarray(states, dtype=np.float32),
                "actions": np.ascontiguousarray(np.clip(actions, 0, N_ACTIONS - 1), dtype=np.int64)}
        return dict(zip(self.outputs, self.session.run(None, feed), strict=True))

    def predict(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, k, 20)`` predicted physical states (as :meth:`FrozenPredictor.predict`)."""
        return self.run(states, actions)["prediction"]

    def predict_risk(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, k + 1)``: ``P(violation at step 1..k)`` then ``P(violation within k)`` (risk head)."""
        if not self.has_risk_head:
            raise ArtifactError(f"{self.path} has no risk head (the artifact was fitted without --risk-head)")
        return self.run(states, actions)["risk"]

    def predict_action_risk(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, 8)``: each candidate's risk for the windows' histories (per-action head)."""
        if not self.has_action_risk:
            raise ArtifactError(f"{self.path} has no per-action risk head (fit with --per-action-risk)")
        return self.run(states, actions)["action_risk"]


def parity(reference: Any, export: OnnxPredictor, states: np.ndarray, actions: np.ndarray
           ) -> dict[str, float]:
    """The largest absolute difference of each output between ``reference`` and ``export`` on windows.

    Raises ArtifactError where one exceeds :data:`PARITY_TOLERANCE` (so a bad export is never written).
    """
    got = export.run(states, actions)
    want = {"prediction": reference.predict(states, actions)}
    if "risk" in got:
        want["risk"] = reference.predict_risk(states, actions)
    if "action_risk" in got:
        want["action_risk"] = reference.predict_action_risk(states, actions)
    out = {name: float(np.max(np.abs(got[name].astype(np.float64) - want[name]))) if len(states) else 0.0
           for name in want}
    for name, worst in out.items():
        if not worst <= PARITY_TOLERANCE[name]:
            raise ArtifactError(f"the ONNX export's {name} differs from the artifact's by {worst:.3g} on "
                                f"{len(states)} windows (more than {PARITY_TOLERANCE[name]:g}); nothing was "
                                "written")
    return out
