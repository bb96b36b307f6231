"""The ONNX export (``export-predictor``): parity with the artifact on real windows, the same shield
decisions, a runtime without torch, and a file that is checked like an artifact."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import safelane
from safelane.predictor.artifact import FrozenPredictor
from safelane.predictor.artifact_meta import ArtifactError
from safelane.predictor.torch_data import WindowDataset

from ..conftest import run_cli, run_docs_section

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    """A per-action and risk-head artifact fitted on counterfactual labels, and its ONNX export."""
    root = tmp_path_factory.mktemp("onnx")
    store, fit = root / "store", root / "fit"
    steps = [("collect", "--policy", "rule", "--episodes", "12", "--num-envs", "4", "--dataset", "cf",
              "--counterfactual", "oracle:2", "--store", store),
             ("fit-rnn", "--dataset", "cf", "--store", store, "--history", "4", "--horizon", "5", "--hidden",
              "16", "--max-epochs", "2", "--per-action-risk", "--risk-head", "--risk-precision", "0.05",
              "--run-dir", fit),
             ("export-predictor", fit / "predictor.safetensors", "--out", fit / "predictor.onnx", "--dataset",
              "cf", "--store", store, "--json")]
    results = []
    for step in steps:
        r = run_cli(*step, "--no-progress") if step[0] != "export-predictor" else run_cli(*step)
        assert r.returncode == 0, (step[0], r.stderr)
        results.append(r)
    return {"store": store, "artifact": fit / "predictor.safetensors", "onnx": fit / "predictor.onnx",
            "report": json.loads(results[-1].stdout), "root": root}


def test_the_export_equals_the_artifact_on_every_test_window(export):
    torch_side = FrozenPredictor.load(export["artifact"])
    onnx_side = safelane.predictor.onnx_runtime.OnnxPredictor.load(export["onnx"])
    windows = WindowDataset("cf", history=4, horizon=5, split="test", store=str(export["store"]))
    states, actions, _ = windows.windows.get(np.asarray(windows.index))
    assert len(states) > 100
    from safelane.predictor.onnx_runtime import PARITY_TOLERANCE, parity

    worst = parity(torch_side, onnx_side, states, actions)
    assert set(worst) == {"prediction", "risk", "action_risk"}
    assert all(worst[k] <= PARITY_TOLERANCE[k] for k in worst)
    report = export["report"]
    assert report["outputs"] == ["prediction", "risk", "action_risk"] and report["windows"] == "given"
    assert report["checked_windows"] == len(states) and onnx_side.source_sha256 == torch_side.sha256
    assert onnx_side.metadata == torch_side.metadata


def decisions(module, episodes: int, seed: int = 0):
    """The executed action and the risk the shield saw at every step of ``episodes`` fixed episodes."""
    env = safelane.SafetyShield(gym.make(safelane.ENV_ID), shield=module)
    actions, risks = [], []
    for e in range(episodes):
        env.reset(seed=seed + e)
        done = False
        while not done:
            _, _, terminated, truncated, info = env.step(1 if len(actions) % 3 else 4)
            actions.append(info["action"])
            risks.append(float(module.last_risk[0]))
            done = terminated or truncated
    return np.asarray(actions), np.asarray(risks)


def test_behind_the_shield_the_export_decides_as_the_artifact_on_fixed_episodes(export):
    config = safelane.HighwayConfig()

    def shield(path, threshold):
        source = safelane.risk_source(f"risk:{path}")
        return safelane.PredictiveShield(source, threshold=threshold, base=safelane.HandcraftedSafety(config))

    _, seen = decisions(shield(export["artifact"], 1.0), episodes=6)
    tau = float(np.median(seen))  # the threshold and the ranking both matter
    chosen = {}
    for name, path in (("torch", export["artifact"]), ("onnx", export["onnx"])):
        module = shield(path, tau)
        chosen[name], _ = decisions(module, episodes=6)
        assert 0 < module.flagged < len(chosen[name])  # some steps flagged, some not
    assert len(chosen["torch"]) == len(chosen["onnx"]) > 300
    assert (chosen["torch"] != chosen["onnx"]).sum() == 0  # every decision the same


def test_the_export_runs_without_torch(export):
    code = ("import sys; sys.modules['torch'] = None\n"   # any import of torch now fails
            "import numpy as np, safelane\n"
            "from safelane.shield.query import RiskQuery\n"
            f"source = safelane.risk_source('risk:{export['onnx']}')\n"
            "query = RiskQuery(np.full((3, 4, 20), 50.0), np.zeros((3, 4), dtype=np.int64))\n"
            "print(type(source).__name__, source.risk_all(query).shape)\n"
            f"print(safelane.risk_source('margin:{export['onnx']}').horizon)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["ActionRisk", "(3,", "8)", "5"]


def test_a_tampered_or_foreign_file_is_refused(export, tmp_path):
    from safelane.predictor.onnx_runtime import OnnxPredictor

    data = export["onnx"].read_bytes()
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(data[:-10] + bytes(10))
    Path(f"{bad}.sha256").write_text(Path(f"{export['onnx']}.sha256").read_text())
    with pytest.raises(ArtifactError, match="does not match its recorded sha256"):
        OnnxPredictor.load(bad)
    lone = tmp_path / "lone.onnx"
    lone.write_bytes(data)
    with pytest.raises(ArtifactError, match="no recorded sha256"):
        OnnxPredictor.load(lone)
    with pytest.raises(ArtifactError, match="dt_s is 1.0 in the artifact but the environment needs 0.5"):
        OnnxPredictor.load(export["onnx"], expect={"dt_s": 0.5})
    import onnx

    model = onnx.load(str(export["onnx"]))
    del model.metadata_props[:]
    foreign = tmp_path / "foreign.onnx"
    onnx.save(model, str(foreign))
    with pytest.raises(ArtifactError, match="no safelane predictor metadata"):
        OnnxPredictor.open(foreign)
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a graph")
    with pytest.raises(ArtifactError, match="not an ONNX model"):
        OnnxPredictor.open(garbage)


def test_bad_exports_are_refused_in_one_line_and_leave_nothing(export, tmp_path, monkeypatch):
    r = run_cli("export-predictor", export["artifact"], "--out", tmp_path / "p.bin")
    assert r.returncode == 2 and "out must be an .onnx file" in r.stderr
    r = run_cli("export-predictor", tmp_path / "none.safetensors", "--out", tmp_path / "p.onnx")
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "does not exist" in r.stderr
    from safelane.predictor import onnx_runtime

    monkeypatch.setitem(onnx_runtime.PARITY_TOLERANCE, "prediction", 0.0)  # no export can match exactly
    r = run_cli("export-predictor", export["artifact"], "--out", tmp_path / "p.onnx")
    assert r.returncode != 0 and "differs from the artifact's" in r.stderr
    assert "nothing was written" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.slow  # another fit and export: about 30 s
def test_a_two_layer_lstm_of_two_modes_exports_its_most_probable_trajectory(export):
    fit = export["root"] / "lstm"
    r = run_cli("fit-rnn", "--dataset", "cf", "--store", export["store"], "--cell", "lstm", "--layers", "2",
                "--modes", "2", "--history", "4", "--horizon", "3", "--hidden", "16", "--max-epochs", "1",
                "--run-dir", fit, "--no-progress")
    assert r.returncode == 0, r.stderr
    r = run_cli("export-predictor", fit / "predictor.safetensors", "--out", fit / "p.onnx", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["windows"] == "drawn" and json.loads(r.stdout)["outputs"] == ["prediction"]
    from safelane.predictor.onnx_runtime import PARITY_TOLERANCE, OnnxPredictor, parity

    windows = WindowDataset("cf", history=4, horizon=3, split="test", store=str(export["store"]))
    states, actions, _ = windows.windows.get(np.asarray(windows.index))
    worst = parity(FrozenPredictor.load(fit / "predictor.safetensors"), OnnxPredictor.load(fit / "p.onnx"),
                   states, actions)
    assert worst["prediction"] <= PARITY_TOLERANCE["prediction"]


def test_the_docs_onnx_example_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scope = run_docs_section("predictor.md", "## Deploying without torch", "## The learned safety module")
    assert scope["deployed"].outputs == ("prediction", "action_risk")
