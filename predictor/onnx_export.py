"""``export-predictor``: a frozen artifact as one ONNX graph, for runtimes without torch.

The graph takes ``states (n, h, 20)`` float32 and ``actions (n, h)`` int64, physical windows as the
artifact does, and returns what the artifact predicts: ``prediction (n, k, 20)`` (the point
prediction; the most probable trajectory of a multi-modal one), ``risk (n, k + 1)`` where it has a
risk head and ``action_risk (n, 8)`` where it has a per-action head, probabilities after the sigmoid.
The artifact's metadata travels in the graph's metadata (:data:`~.artifact_meta.METADATA_KEY`, with the
artifact's sha256 as ``safelane.source_sha256``), so :class:`~.onnx_runtime.OnnxPredictor` checks it
as :class:`~.artifact.FrozenPredictor` checks an artifact; a ``.sha256`` sidecar is written as for an
artifact. The export is checked before it lands: onnxruntime must reproduce the artifact's outputs on
``check`` windows within :data:`~.onnx_runtime.PARITY_TOLERANCE`, or nothing is written.

Exporting needs ``onnx``, ``onnxscript`` and ``onnxruntime`` (the ``onnx`` extra); running the export
needs ``onnxruntime`` and numpy only.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .artifact import FrozenPredictor
from .artifact_meta import METADATA_KEY, ArtifactError, replace_with_sidecar
from .onnx_runtime import SOURCE_KEY, OnnxPredictor, outputs_for, parity

OPSET = 18
"""ONNX opset of the export (onnxruntime 1.18 and later run it)."""


class ExportedGraph(nn.Module):
    """The artifact's outputs from one encoding of each window (what the ONNX graph computes)."""

    def __init__(self, predictor: FrozenPredictor) -> None:
        super().__init__()
        self.model = predictor.model.eval()
        self.outputs = outputs_of(predictor)

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The outputs of :func:`outputs_of`, in order."""
        model = self.model
        code = model.encode(states, actions)
        out = [model.denormalize(states, model.deltas_from(code))]
        if "risk" in self.outputs:
            out.append(torch.sigmoid(model.risk_logits(code)))
        if "action_risk" in self.outputs:
            out.append(torch.sigmoid(model.action_risk_logits(states, actions)))
        return tuple(out)


def outputs_of(predictor: Any) -> tuple[str, ...]:
    """The outputs an artifact's export has (:func:`~.onnx_runtime.outputs_for` of its heads)."""
    return outputs_for(predictor.has_risk_head, predictor.has_action_risk)


def export_onnx(artifact: str | Path | FrozenPredictor, out: str | Path,
                check: tuple[np.ndarray, np.ndarray] | None = None, seed: int = 0) -> dict[str, Any]:
    """Export the artifact ``artifact`` to ``out`` (``.onnx``); returns what was written and checked.

    Args:
        artifact: a ``fit-rnn`` ``predictor.safetensors`` (verified as :meth:`FrozenPredictor.load` does),
            or the artifact already loaded.
        out: the ONNX file; its ``.sha256`` sidecar is written beside it.
        check: physical windows ``(states, actions)`` the export must reproduce the artifact on; None:
            256 windows drawn from the artifact's training statistics.
        seed: seeds those drawn windows.
    """
    out = Path(out)
    if out.suffix != ".onnx":
        raise ArtifactError(f"{out}: an ONNX export's file name must end in .onnx")
    predictor = artifact if isinstance(artifact, FrozenPredictor) else FrozenPredictor.load(artifact)
    states, actions = check if check is not None else drawn_windows(predictor, 256, seed)
    graph = ExportedGraph(predictor).eval()
    n = torch.export.Dim("n", min=1)
    example = (torch.as_tensor(states[:2], dtype=torch.float32),
               torch.as_tensor(actions[:2], dtype=torch.int64))
    report: dict[str, Any] = {}

    def write(tmp: str) -> None:
        import onnx

        with _quiet_exporter():
            program = torch.onnx.export(graph, example, dynamo=True, opset_version=OPSET,
                                        input_names=["states", "actions"], output_names=list(graph.outputs),
                                        dynamic_shapes=({0: n}, {0: n}), external_data=False, verbose=False)
        proto = program.model_proto
        for key, value in ((METADATA_KEY, json.dumps(predictor.metadata, sort_keys=True)),
                           (SOURCE_KEY, predictor.sha256 or "")):
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save(proto, tmp)
        report.update(parity(predictor, OnnxPredictor.open(tmp), states, actions))  # refuses a bad export

    digest = replace_with_sidecar(out, write)  # as an artifact is written
    return {"artifact": str(predictor.path), "out": str(out), "sha256": digest,
            "outputs": list(graph.outputs), "checked_windows": int(len(states)),
            "windows": "given" if check is not None else "drawn", "max_abs_difference": report}


@contextlib.contextmanager
def _quiet_exporter():
    """The exporter's step lines (stdout), warnings and log records kept off the command's output."""
    import logging
    import warnings

    loggers = [logging.getLogger(name) for name in ("torch.onnx", "torch._dynamo", "torch.export", "torch")]
    levels = [log.level for log in loggers]
    try:
        for log in loggers:
            log.setLevel(logging.ERROR)
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for log, level in zip(loggers, levels, strict=True):
            log.setLevel(level)


def drawn_windows(predictor: FrozenPredictor, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` windows of states drawn around the artifact's training mean (± its std) and uniform actions."""
    rng = np.random.default_rng(seed)
    h = int(predictor.metadata["history"])
    mean = predictor.model.state_mean.numpy()
    std = predictor.model.state_std.numpy()
    states = (mean + std * rng.standard_normal((n, h, len(mean)))).astype(np.float32)
    return states, rng.integers(0, 8, (n, h)).astype(np.int64)
