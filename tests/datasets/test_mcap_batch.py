"""The batched MCAP encoder writes what the per-row path writes: every decoded message is equal."""

import json

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from safelane.datasets import mcap
from safelane.datasets.mcap import SCENE_TOPIC, STEP_TOPIC, TF_TOPIC, ExportSettings, export_mcap
from safelane.datasets.schema import ADDED_IN_2_2
from safelane.datasets.store import DatasetStore

from ..conftest import publish
from .test_mcap import make_frame

DECODERS = {STEP_TOPIC: json.loads, SCENE_TOPIC: SceneUpdate.FromString, TF_TOPIC: FrameTransform.FromString}


def decoded(path):
    """Every message as (topic, log time, sequence, decoded payload), and the metadata records."""
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        messages = [(channel.topic, m.log_time, m.sequence, DECODERS[channel.topic](m.data))
                    for _, channel, m in reader.iter_messages(log_time_order=False)]
        return messages, [(r.name, r.metadata) for r in reader.iter_metadata()]


def both_paths(tmp_path, monkeypatch, frame, settings=None):
    """The file of the batched path and that of the per-row path (the reference), decoded."""
    export_mcap(frame, tmp_path / "batch.mcap", "ds", settings)
    with monkeypatch.context() as patch:
        patch.setattr(mcap, "rows", lambda columns: None)  # every batch goes row by row
        export_mcap(frame, tmp_path / "rows.mcap", "ds", settings)
    return decoded(tmp_path / "batch.mcap"), decoded(tmp_path / "rows.mcap")


@pytest.fixture(scope="module")
def rollout_frame(tmp_path_factory):
    store = DatasetStore(tmp_path_factory.mktemp("store"))
    publish(store, "roll", 40, seed=3)
    return store.read_table("roll").to_pandas()


def test_simulated_rollouts_decode_alike(tmp_path, monkeypatch, rollout_frame):
    assert rollout_frame.collision.any() and (rollout_frame.collision_vehicle >= 0).any()  # hits drawn red
    assert rollout_frame.n_traffic.max() > 6  # observed and unobserved traffic
    settings = ExportSettings(start_time_ns=1_700_000_000_123_456_789, step_ns=500_000_000)
    monkeypatch.setattr(mcap, "BATCH_ROWS", 1000)  # several batches, an episode across two
    batch, rows = both_paths(tmp_path, monkeypatch, rollout_frame, settings)
    assert len(batch[0]) == 3 * len(rollout_frame)
    assert batch == rows
    scenes = [m[3] for m in batch[0] if m[0] == SCENE_TOPIC]
    colours = {(c.color.r, c.color.g, c.color.b) for s in scenes for c in s.entities[0].cubes}
    assert len(colours) == 4  # ego, traffic, observed, hit
    assert any(s.entities[0].texts for s in scenes)  # the collision labels


def test_awkward_values_and_legacy_frames_decode_alike(tmp_path, monkeypatch):
    frame = make_frame()  # -0.0, subnormals, empty traffic, unknown responsibility
    assert both_paths(tmp_path, monkeypatch, frame)[0] == both_paths(tmp_path, monkeypatch, frame)[1]
    legacy = frame.drop(columns=list(ADDED_IN_2_2))  # a version written before schema 2.2
    batch, rows = both_paths(tmp_path, monkeypatch, legacy)
    assert batch == rows and batch[0][0][3]["collision_cause"] == "none"


def test_a_frame_the_batch_cannot_vouch_for_is_checked_row_by_row(tmp_path):
    frame = make_frame()
    frame.at[7, "state"] = np.full(19, 1.0, dtype=np.float32)
    with pytest.raises(mcap.McapFormatError, match="cannot export row 7: field 'state'"):
        export_mcap(frame, tmp_path / "bad.mcap", "ds")
    assert list(tmp_path.iterdir()) == []
