"""fit-rnn --strategy ddp: two CPU processes (gloo) train one predictor; only rank 0 writes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from safelane.datasets.store import DatasetStore
from safelane.predictor.artifact import FrozenPredictor
from safelane.predictor.data import load_windows
from safelane.predictor.lightning import PredictorModule, WindowBatches

from ..conftest import publish, run_cli

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_a_two_process_fit_trains_one_artifact_that_beats_its_physics_start(tmp_path):
    store = DatasetStore(tmp_path / "store")
    publish(store, "roll", 48, seed=3)
    run = tmp_path / "p"
    r = subprocess.run([sys.executable, "cli.py", "fit-rnn", "--dataset", "roll", "--store", str(store.root),
                        "--run-dir", str(run), "--strategy", "ddp", "--devices", "2", "--hidden", "16",
                        "--max-epochs", "8", "--batch-size", "128", "--no-progress"], cwd=ROOT,
                       capture_output=True, text=True,
                       timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.count("fitted gru on roll@v1") == 1 and "rank 0 evaluates and writes" in r.stdout
    frozen = FrozenPredictor.load(run / "predictor.safetensors")
    assert frozen.metadata["fit"]["strategy"] == "ddp" and frozen.metadata["fit"]["devices"] == 2
    report = json.loads((run / "report.json").read_text())
    assert report["split"] == "test"
    assert report["summary"]["model_ade_m"] < report["summary"]["constant_velocity_ade_m"]
    data = load_windows(store, "roll@v1", 10, 5)
    val = data.windows.split((0.8, 0.1, 0.1), seed=0)[1]
    model = frozen.model
    module = PredictorModule(model)

    def val_loss():
        with torch.no_grad():
            batches = WindowBatches(data.windows, val, 256, False, 0)
            return np.mean([module.loss(*b).item() for b in batches])

    trained = val_loss()
    with torch.no_grad():                     # a zero head is exactly the constant-velocity baseline
        model.head.weight.zero_()
        model.head.bias.zero_()
    assert trained < val_loss()


@pytest.mark.parametrize("args", [("--devices", "2"), ("--num-nodes", "2"),
                                  ("--strategy", "ddp", "--devices", "0")])
def test_several_processes_need_ddp(tmp_path, args):
    r = run_cli("fit-rnn", "--dataset", "roll", "--store", str(tmp_path), "--run-dir", str(tmp_path / "p"),
                *args)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "p").exists()
