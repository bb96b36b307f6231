"""``export-predictor``: a frozen predictor as an ONNX file that runs without torch."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from safelane.core.options import Command, Session, positional


@dataclass(frozen=True)
class ExportPredictorOptions:
    """Options of ``safelane export-predictor``."""

    artifact: str = positional()
    """A ``fit-rnn`` predictor.safetensors."""
    out: str
    """The ONNX file to write (``.onnx``; its ``.sha256`` sidecar beside it)."""
    dataset: str | None = None
    """A dataset version whose windows the export is checked on (NAME or NAME@vN; its test split as the
    fit splits it); default: windows drawn from the artifact's training statistics."""
    windows: int = 1024
    """Windows the check compares the export with the artifact on (at most)."""
    store: str | None = None
    """Dataset store root for ``dataset`` (default $SAFELANE_STORE or ./data)."""

    def __post_init__(self) -> None:
        from safelane.core.checks import check_range
        from safelane.core.errors import ConfigError

        check_range("windows", self.windows, at_least=2)
        if not self.out.endswith(".onnx"):
            raise ConfigError(f"out must be an .onnx file, got {self.out!r}")


def run_command(options: ExportPredictorOptions, session: Session) -> dict[str, Any]:
    """Export, check on the windows and write the file and its sidecar."""
    from safelane.core.checks import require_modules
    from safelane.core.fileio import check_file_target

    require_modules("export-predictor", ("onnx", "onnxscript", "onnxruntime"), "onnx")
    from safelane.predictor.artifact import FrozenPredictor
    from safelane.predictor.onnx_export import export_onnx

    out = check_file_target(options.out, "out")
    predictor = FrozenPredictor.load(options.artifact)
    return export_onnx(predictor, out, _windows(options, predictor.metadata))


def _windows(options: ExportPredictorOptions, meta: dict[str, Any]):
    """The check's real windows (the dataset's test split), or None for drawn ones."""
    if options.dataset is None:
        return None
    import numpy as np

    from safelane.datasets.opening import store_root
    from safelane.predictor.torch_data import WindowDataset

    data = WindowDataset(options.dataset, history=int(meta["history"]), horizon=int(meta["horizon"]),
                         split="test", store=store_root(options.store))
    if len(data) == 0:
        from safelane.core.errors import ConfigError

        raise ConfigError(f"{options.dataset} has no test windows of history {meta['history']} and horizon "
                          f"{meta['horizon']} to check the export on")
    picked = np.unique(np.linspace(0, len(data) - 1, min(options.windows, len(data))).astype(int))
    states, actions, _ = data.windows.get(np.asarray(data.index)[picked])
    return np.asarray(states, dtype=np.float32), np.asarray(actions, dtype=np.int64)


def _render(done: dict[str, Any], options: ExportPredictorOptions) -> str:
    worst = ", ".join(f"{k} {v:.2g}" for k, v in done["max_abs_difference"].items())
    return (f"wrote {done['out']} ({', '.join(done['outputs'])}); onnxruntime matches the artifact on "
            f"{done['checked_windows']} {done['windows']} windows: max |difference| {worst}")


COMMAND = Command(
    config=ExportPredictorOptions, run=run_command, render=_render, progress=False, config_file=False,
    to_json=lambda done: json.loads(json.dumps(done)),
    description="Export a frozen predictor (its point prediction, and its risk and per-action heads where "
                "it has them) to one ONNX file that onnxruntime runs without torch (risk:FILE.onnx is a "
                "risk source). The export is checked against the artifact on windows (--dataset: a version's "
                "test windows) and written only if every output agrees within the stated tolerance "
                "(docs/predictor.md). Needs the onnx extra (pip install 'safelane[onnx]').",
)
"""``safelane export-predictor``."""
