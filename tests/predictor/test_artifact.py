"""The frozen artifact: round trip, integrity, no unpickling, and metadata checks."""

import json
import pickle

import numpy as np
import pytest
import torch

from safelane.predictor.artifact import ArtifactError, FrozenPredictor, save_artifact
from safelane.predictor.config import PredictorConfig
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer


@pytest.fixture
def artifact(tmp_path):
    rng = np.random.default_rng(0)
    states = (rng.standard_normal((64, 10, 20)) * 10).astype(np.float32)
    torch.manual_seed(0)
    model = StatePredictor(PredictorConfig(cell="lstm", hidden=12), Normalizer.fit(states, states[:, :5]))
    path = save_artifact(tmp_path / "predictor.safetensors", model, {"dt_s": 1.0, "dataset": "r@v1"})
    return path, model, states, rng.integers(0, 8, (64, 10))


def test_round_trip_gives_identical_predictions(artifact):
    path, model, states, actions = artifact
    frozen = FrozenPredictor.load(path, expect={"history": 10, "horizon": 5, "dt_s": 1.0})
    with torch.no_grad():
        ref = model(torch.from_numpy(states), torch.from_numpy(actions)).numpy()
    np.testing.assert_array_equal(frozen.predict(states, actions), ref)
    assert frozen.metadata["dataset"] == "r@v1" and frozen.metadata["cell"] == "lstm"


def test_flipped_byte_is_refused(artifact):
    path = artifact[0]
    data = bytearray(path.read_bytes())
    data[-10] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="sha256"):
        FrozenPredictor.load(path)


class Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("name", ["evil.safetensors", "evil.ckpt", "evil.pt"])
def test_pickle_payload_is_refused_without_running(tmp_path, name):
    marker = tmp_path / "pwned"
    path = tmp_path / name
    path.write_bytes(pickle.dumps(Payload(str(marker))))
    import hashlib

    (tmp_path / f"{name}.sha256").write_text(hashlib.sha256(path.read_bytes()).hexdigest())
    with pytest.raises(ArtifactError, match="not a safetensors" if name.endswith(".safetensors")
                       else "not a frozen predictor.*never loaded"):
        FrozenPredictor.load(path)
    assert not marker.exists()


def test_missing_sidecar_and_mismatched_metadata(artifact, tmp_path):
    path = artifact[0]
    with pytest.raises(ArtifactError, match="horizon is 5 in the artifact but the environment needs 3"):
        FrozenPredictor.load(path, expect={"horizon": 3})
    with pytest.raises(ArtifactError, match="dt_s"):
        FrozenPredictor.load(path, expect={"dt_s": 0.5})
    (tmp_path / "predictor.safetensors.sha256").unlink()
    with pytest.raises(ArtifactError, match="no recorded sha256"):
        FrozenPredictor.load(path)


def test_wrong_feature_names_are_refused(tmp_path):
    from safetensors.torch import load_file, save_file

    rng = np.random.default_rng(1)
    states = rng.standard_normal((8, 10, 20)).astype(np.float32)
    model = StatePredictor(PredictorConfig(hidden=4), Normalizer.fit(states, states[:, :5]))
    path = save_artifact(tmp_path / "p.safetensors", model, {})
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as fh:
        meta = json.loads(fh.metadata()["safelane.predictor"])
    meta["feature_names"][0] = "ego_x"
    save_file(load_file(str(path)), str(path), metadata={"safelane.predictor": json.dumps(meta)})
    import hashlib

    (tmp_path / "p.safetensors.sha256").write_text(hashlib.sha256(path.read_bytes()).hexdigest())
    with pytest.raises(ArtifactError, match="feature names"):
        FrozenPredictor.load(path)


def resign_metadata(path, update):
    """Rewrite the artifact's metadata and its sidecar hash (a deliberate, consistent tamper)."""
    import hashlib

    from safetensors import safe_open
    from safetensors.torch import save

    with safe_open(str(path), framework="pt") as fh:
        meta = json.loads(fh.metadata()["safelane.predictor"])
        tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    update(meta, tensors)
    data = save(tensors, metadata={"safelane.predictor": json.dumps(meta)})
    path.write_bytes(data)
    path.with_name(path.name + ".sha256").write_text(f"{hashlib.sha256(data).hexdigest()}  {path.name}\n")


@pytest.mark.parametrize("update, message", [
    (lambda m, t: m.update(hidden=10_000_000), "hidden must be in"),
    (lambda m, t: m.update(history=999), "history must be in"),
    (lambda m, t: m.update(split="all"), "'split' must be list"),
    (lambda m, t: m.update(split=[0.5, 0.5, 0.5]), "three fractions"),
    (lambda m, t: m.update(split_seed=-1), "split_seed"),
    (lambda m, t: m.update(split_seed="0"), "'split_seed' must be int"),
    (lambda m, t: m.update(parent_artifact={"path": 3}), "parent_artifact.path"),
    (lambda m, t: m.update(parent_artifact="x"), "parent_artifact"),
    (lambda m, t: m.update(dt_s=float("inf")), "dt_s"),
    (lambda m, t: m.update(fit={"history": 3}), "differ from the fit"),
    (lambda m, t: t["head.weight"].fill_(float("nan")), "NaN or infinite"),
])
def test_tampered_but_resigned_metadata_is_refused_before_allocation(artifact, update, message):
    path = artifact[0]
    resign_metadata(path, update)
    with pytest.raises(ArtifactError, match=message):
        FrozenPredictor.load(path)


def test_saving_non_finite_weights_is_refused(artifact, tmp_path):
    model = artifact[1]
    with torch.no_grad():
        next(model.parameters()).fill_(float("inf"))
    with pytest.raises(ArtifactError, match="NaN or infinite"):
        save_artifact(tmp_path / "bad.safetensors", model, {})
    assert not list(tmp_path.glob("bad*"))


def test_predict_refuses_another_history_length(artifact):
    path, _, states, actions = artifact
    frozen = FrozenPredictor.load(path)
    with pytest.raises(ArtifactError, match="predict needs states"):
        frozen.predict(states[:, :4], actions[:, :4])
    with pytest.raises(ArtifactError, match="predict needs states"):
        frozen.predict(states[:2], actions[:3])


def test_a_sidecar_naming_old_and_new_accepts_both_and_is_rewritten_to_one(artifact):
    path, model, _, _ = artifact
    old = path.read_bytes()
    save_artifact(path, model, {"dt_s": 1.0, "dataset": "r@v2"})
    assert len(path.with_name(path.name + ".sha256").read_text().splitlines()) == 1
    import hashlib

    new = path.read_bytes()
    sidecar = path.with_name(path.name + ".sha256")
    sidecar.write_text("".join(f"{hashlib.sha256(b).hexdigest()}  {path.name}\n" for b in (new, old)))
    FrozenPredictor.load(path)
    path.write_bytes(old)  # a kill between the two renames leaves the old file with that sidecar
    assert FrozenPredictor.load(path).metadata["dataset"] == "r@v1"
