"""MCAP export/import of rollout datasets: exact round trip, Foxglove scene, and refusal of bad files."""

import json

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from safelane.core.errors import SafelaneError
from safelane.datasets.mcap import (
    COLUMNS,
    SCENE_TOPIC,
    STEP_JSON_SCHEMA,
    STEP_SCHEMA_NAME,
    STEP_TOPIC,
    TF_TOPIC,
    ExportSettings,
    McapFormatError,
    export_mcap,
    import_mcap,
)

N_TRAFFIC = [[0, 2, 3, 1, 0], [4, 4, 0, 1, 2]]
"""Traffic count of every step of the two synthetic episodes (zero included)."""


def make_frame() -> pd.DataFrame:
    """Two episodes of five steps with awkward float32 values (not short decimals, -0.0, tiny)."""
    rng = np.random.default_rng(7)
    rows = []
    for episode, counts in enumerate(N_TRAFFIC):
        for step, n in enumerate(counts):
            obs = rng.normal(0.0, 30.0, 20).astype(np.float32)
            obs[3] = np.float32(-0.0)
            obs[4] = np.float32(1e-40)  # subnormal
            rows.append({
                "episode_id": 10 + episode, "step": step, "state": obs,
                "policy_action": int(rng.integers(8)), "action": int(rng.integers(8)),
                "reward": np.float32(rng.normal()),
                "next_state": rng.normal(0.0, 30.0, 20).astype(np.float32),
                "terminated": step == 4 and episode == 0, "truncated": step == 4 and episode == 1,
                "collision": step == 4 and episode == 0, "override": bool(step % 2),
                "rule_violation": step == 3, "n_traffic": n, "seed": 2**40 + episode,
                "ego_y": np.float32(rng.uniform(0, 7.2)), "ego_v": np.float32(rng.uniform(22, 32)),
                "traffic_dx": rng.uniform(-120, 120, n).astype(np.float32),
                "traffic_y": rng.uniform(0, 7.2, n).astype(np.float32),
                "traffic_v": rng.uniform(20, 30, n).astype(np.float32),
                "cost": np.float32(step == 3),
                "collision_cause": "cut_in" if step == 4 and episode == 0 else "none",
                "ego_responsible": False if episode == 0 else None,  # unknown in episode 1
                "collision_vehicle": -1,
            })
    frame = pd.DataFrame(rows)
    dtypes = {"episode_id": "int64", "step": "int32", "seed": "int64", "n_traffic": "int16",
              "policy_action": "int8", "action": "int8", "reward": "float32", "ego_y": "float32",
              "ego_v": "float32", "cost": "float32", "ego_responsible": "boolean",
              "collision_vehicle": "int16"}
    return frame.astype(dtypes)


def good_record(**changes) -> dict:
    """A valid step message (as a Python dict), with ``changes`` applied."""
    record = {name: 0 for name in ("episode_id", "step", "policy_action", "action", "n_traffic", "seed")}
    record.update(reward=0.5, ego_y=0.0, ego_v=25.0, state=[0.0] * 20, next_state=[1.0] * 20,
                  traffic_dx=[], traffic_y=[], traffic_v=[])
    record.update(dict.fromkeys(("terminated", "truncated", "collision", "override", "rule_violation"),
                                False))
    record.update(changes)
    return record


def write_by_hand(path, payloads, schema_name=STEP_SCHEMA_NAME, message_encoding="json"):
    """An MCAP file whose step channel holds the given raw payloads (bytes or JSON-able values)."""
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema(schema_name, "jsonschema", json.dumps(STEP_JSON_SCHEMA).encode())
        channel = writer.register_channel(STEP_TOPIC, message_encoding, schema)
        for i, payload in enumerate(payloads):
            data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
            writer.add_message(channel, log_time=i, data=data, publish_time=i)
        writer.finish()


@pytest.fixture
def frame() -> pd.DataFrame:
    return make_frame()


@pytest.fixture
def exported(tmp_path, frame):
    path = tmp_path / "rollout.mcap"
    assert export_mcap(frame, path, "ds-test") == len(frame) == 10
    return path


def test_round_trip_is_exact(exported, frame):
    back, _ = import_mcap(exported)
    assert list(back.columns) == list(COLUMNS)
    assert len(back) == len(frame)
    for name in COLUMNS:
        if name in ("collision_cause", "ego_responsible"):
            assert back[name].astype(object).where(back[name].notna(), None).tolist() == \
                frame[name].astype(object).where(frame[name].notna(), None).tolist(), name
        elif frame[name].dtype == object:
            assert back[name].dtype == object
            for want, got in zip(frame[name], back[name], strict=True):
                assert got.dtype == np.float32
                assert np.array_equal(want.view(np.uint32), got.view(np.uint32)), name  # bit-identical
        else:
            assert back[name].dtype == frame[name].dtype, name
            assert np.array_equal(back[name].to_numpy().view(np.uint8),
                                  frame[name].to_numpy().view(np.uint8)), name


def test_metadata_round_trip(exported):
    _, meta = import_mcap(exported)
    assert meta == {"dataset_id": "ds-test", "format": "safelane.mcap/1", "steps": "10", "start_time_ns": "0",
                    "step_ns": "1000000000"}


def test_file_without_metadata_gives_empty_dict(tmp_path):
    path = tmp_path / "bare.mcap"
    write_by_hand(path, [good_record(), good_record(step=1)])
    back, meta = import_mcap(path)
    assert meta == {}
    assert back["step"].tolist() == [0, 1]


def test_empty_frame_round_trips(tmp_path, frame):
    path = tmp_path / "empty.mcap"
    assert export_mcap(frame.iloc[:0], path, "empty") == 0
    back, meta = import_mcap(path)
    assert len(back) == 0 and list(back.columns) == list(COLUMNS)
    assert meta["steps"] == "0"


def test_log_times_are_one_second_steps_across_episodes(exported):
    with open(exported, "rb") as stream:
        times = {topic: [] for topic in (STEP_TOPIC, SCENE_TOPIC, TF_TOPIC)}
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            times[channel.topic].append(message.log_time)
    expected = [i * 1_000_000_000 for i in range(10)]
    assert times[STEP_TOPIC] == times[SCENE_TOPIC] == times[TF_TOPIC] == expected


def test_scene_channel_decodes_as_foxglove_scene_update(exported, frame):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    with open(exported, "rb") as stream:
        reader = make_reader(stream)
        channels = reader.get_summary().channels.values()
        scene = [c for c in channels if c.topic == SCENE_TOPIC]
        assert len(scene) == 1 and scene[0].message_encoding == "protobuf"
        assert reader.get_summary().schemas[scene[0].schema_id].name == "foxglove.SceneUpdate"
        updates = [SceneUpdate.FromString(m.data) for _, _, m in reader.iter_messages(topics=[SCENE_TOPIC])]
    assert len(updates) == len(frame)
    row = 2  # episode 0, step 2: three traffic vehicles
    (entity,) = updates[row].entities
    assert len(entity.cubes) == 1 + N_TRAFFIC[0][2] == 4
    ego, first = entity.cubes[0], entity.cubes[1]
    assert ego.pose.position.x == 0.0
    assert ego.pose.position.y == pytest.approx(float(frame["ego_y"][row]))
    assert first.pose.position.x == pytest.approx(float(frame["traffic_dx"][row][0]))
    assert first.pose.position.y == pytest.approx(float(frame["traffic_y"][row][0]))
    assert (ego.size.x, ego.size.y) == pytest.approx((4.5, 1.8))
    assert (ego.color.r, ego.color.g, ego.color.b) != (first.color.r, first.color.g, first.color.b)
    assert len(entity.lines) == 4  # 3 lanes -> 4 boundaries
    ys = sorted(line.points[0].y for line in entity.lines)
    assert ys == pytest.approx([-1.8, 1.8, 5.4, 9.0])
    assert all((line.points[0].x, line.points[-1].x) == (-120.0, 120.0) for line in entity.lines)
    assert [len(u.entities[0].cubes) for u in updates] == [1 + n for counts in N_TRAFFIC for n in counts]


def test_lane_geometry_follows_arguments(tmp_path, frame):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    path = tmp_path / "two.mcap"
    export_mcap(frame, path, "ds", ExportSettings(lane_width_m=4.0, n_lanes=2))
    with open(path, "rb") as stream:
        _, _, message = next(make_reader(stream).iter_messages(topics=[SCENE_TOPIC]))
    lines = SceneUpdate.FromString(message.data).entities[0].lines
    assert sorted(line.points[0].y for line in lines) == pytest.approx([-2.0, 2.0, 6.0])


@pytest.mark.parametrize(("bad", "field", "index"), [
    ({"state": [0.0] * 19}, "state", 1),
    ({"action": 9}, "action", 1),
    ({"policy_action": -1}, "policy_action", 1),
    ({"terminated": 1}, "terminated", 1),
    ({"step": 1.5}, "step", 1),
    ({"reward": "high"}, "reward", 1),
    ({"n_traffic": 2, "traffic_dx": [1.0, 2.0], "traffic_y": [0.0], "traffic_v": [20.0, 21.0]},
     "traffic_y", 1),
    ({"next_state": [0.0] * 19 + [True]}, "next_state", 1),
    ({"ego_v": 1e39}, "ego_v", 1),
])
def test_bad_field_names_index_topic_and_field(tmp_path, bad, field, index):
    path = tmp_path / "bad.mcap"
    write_by_hand(path, [good_record(), good_record(**bad), good_record()])
    with pytest.raises(McapFormatError) as info:
        import_mcap(path)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(f"message {index} on {STEP_TOPIC}: field '{field}'")


def test_state_of_length_19_message(tmp_path):
    path = tmp_path / "bad.mcap"
    write_by_hand(path, [good_record()] * 3 + [good_record(state=[0.0] * 19)])
    with pytest.raises(McapFormatError, match=r"^message 3 on /safelane/step: field 'state' must be a "
                                              r"list of 20 numbers$"):
        import_mcap(path)


@pytest.mark.parametrize(("payload", "needle"), [
    (b"{not json", "not valid JSON"),
    (b"\xff\xfe", "not valid JSON"),
    (b'{"reward": NaN}', "not valid JSON"),
    (b"[1, 2]", "must be a JSON object"),
])
def test_unparseable_message_is_refused(tmp_path, payload, needle):
    path = tmp_path / "bad.mcap"
    write_by_hand(path, [payload])
    with pytest.raises(McapFormatError, match=f"^message 0 on {STEP_TOPIC}: {needle}"):
        import_mcap(path)


def test_missing_and_unknown_fields_are_refused(tmp_path):
    path = tmp_path / "bad.mcap"
    record = good_record()
    del record["seed"]
    write_by_hand(path, [record])
    with pytest.raises(McapFormatError, match="message 0 on /safelane/step: field 'seed' is missing"):
        import_mcap(path)
    write_by_hand(path, [good_record(extra=1)])
    with pytest.raises(McapFormatError, match="field 'extra' is not a field"):
        import_mcap(path)


@pytest.mark.parametrize(("schema_name", "encoding"), [("other.Step", "json"), (STEP_SCHEMA_NAME, "cbor")])
def test_unknown_schema_is_refused(tmp_path, schema_name, encoding):
    path = tmp_path / "other.mcap"
    write_by_hand(path, [good_record()], schema_name=schema_name, message_encoding=encoding)
    with pytest.raises(McapFormatError, match=r"unknown schema .* on /safelane/step"):
        import_mcap(path)


def test_file_without_step_channel_is_refused(tmp_path):
    path = tmp_path / "nostep.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        channel = writer.register_channel("/other", "json", 0)
        writer.add_message(channel, log_time=0, data=b"{}", publish_time=0)
        writer.finish()
    with pytest.raises(McapFormatError, match="no /safelane/step channel"):
        import_mcap(path)


def test_non_mcap_file_is_refused(tmp_path):
    path = tmp_path / "noise.mcap"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(McapFormatError, match="not an MCAP file") as info:
        import_mcap(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("fraction", [0.5, 0.9, 0.0])
def test_truncated_file_is_refused(tmp_path, exported, fraction):
    data = exported.read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(McapFormatError) as info:
        import_mcap(path)
    assert str(info.value).startswith(str(path))
    assert "\n" not in str(info.value)


def test_corrupt_chunk_is_refused(tmp_path, exported):
    data = bytearray(exported.read_bytes())
    middle = len(data) // 3
    data[middle:middle + 16] = bytes(16)
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(McapFormatError):
        import_mcap(path)


def test_missing_file_is_a_safelane_error(tmp_path):
    with pytest.raises(SafelaneError, match="cannot read"):
        import_mcap(tmp_path / "absent.mcap")


def test_step_count_must_match_metadata(tmp_path):
    path = tmp_path / "short.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema(STEP_SCHEMA_NAME, "jsonschema", b"{}")
        channel = writer.register_channel(STEP_TOPIC, "json", schema)
        writer.add_message(channel, log_time=0, data=json.dumps(good_record()).encode(), publish_time=0)
        writer.add_metadata("safelane", {"dataset_id": "x", "format": "safelane.mcap/1", "steps": "2"})
        writer.finish()
    with pytest.raises(McapFormatError, match="says 2 steps but the file holds 1"):
        import_mcap(path)


def test_export_is_atomic_and_leaves_no_temporary_file(tmp_path, frame):
    path = tmp_path / "rollout.mcap"
    path.write_bytes(b"old content")
    export_mcap(frame, path, "ds")
    assert [p.name for p in tmp_path.iterdir()] == ["rollout.mcap"]
    assert len(import_mcap(path)[0]) == len(frame)


def test_failed_export_keeps_old_file_and_leaves_no_temporary(tmp_path, frame):
    path = tmp_path / "rollout.mcap"
    path.write_bytes(b"old content")
    frame.at[7, "state"] = frame.at[7, "state"][:19]
    with pytest.raises(McapFormatError, match="cannot export row 7: field 'state' must be a list of 20"):
        export_mcap(frame, path, "ds")
    assert [p.name for p in tmp_path.iterdir()] == ["rollout.mcap"]
    assert path.read_bytes() == b"old content"


@pytest.mark.parametrize(("column", "value", "field"), [
    ("action", 8, "action"), ("reward", np.float32("nan"), "reward"),
    ("n_traffic", 5, "traffic_dx"),
])
def test_export_refuses_rows_the_format_cannot_carry(tmp_path, frame, column, value, field):
    frame[column] = frame[column].astype(object)
    frame.at[3, column] = value
    with pytest.raises(McapFormatError, match=f"cannot export row 3: field '{field}'"):
        export_mcap(frame, tmp_path / "x.mcap", "ds")
    assert list(tmp_path.iterdir()) == []


def test_export_refuses_missing_columns(tmp_path, frame):
    with pytest.raises(McapFormatError, match="lacks column"):
        export_mcap(frame.drop(columns=["seed"]), tmp_path / "x.mcap", "ds")


def test_step_messages_are_plain_json(exported):
    with open(exported, "rb") as stream:
        reader = make_reader(stream)
        schema, channel, message = next(reader.iter_messages(topics=[STEP_TOPIC]))
    assert (schema.name, schema.encoding) == (STEP_SCHEMA_NAME, "jsonschema")
    assert channel.message_encoding == "json"
    assert json.loads(schema.data) == STEP_JSON_SCHEMA
    assert set(json.loads(message.data)) == set(COLUMNS)


def test_a_collision_is_coloured_and_labelled_in_the_scene(tmp_path, frame):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    frame = frame.copy()
    row = 2  # episode 0, step 2 (three vehicles) made a collision with vehicle 1 that was the ego's
    frame.loc[row, ["collision", "terminated"]] = True
    frame.loc[row, "collision_cause"], frame.loc[row, "ego_responsible"] = "ego_lane_change", True
    frame.loc[row, "collision_vehicle"] = 1
    frame = frame.drop(index=[3, 4]).reset_index(drop=True)  # the episode ends there
    path = tmp_path / "hit.mcap"
    export_mcap(frame, path, "ds")
    with open(path, "rb") as stream:
        updates = [SceneUpdate.FromString(m.data) for _, _, m in
                   make_reader(stream).iter_messages(topics=[SCENE_TOPIC])]
    (entity,) = updates[row].entities
    red = [(c.color.r, c.color.g, c.color.b) == pytest.approx((0.9, 0.1, 0.1)) for c in entity.cubes]
    assert red == [True, False, True, False]  # the ego and vehicle 1
    assert [t.text for t in entity.texts] == ["ego_lane_change: the ego's fault (RSS)"]
    assert not updates[row - 1].entities[0].texts
    meta = {kv.key: kv.value for kv in entity.metadata}
    assert meta["collision_cause"] == "ego_lane_change" and meta["ego_responsible"] == "True"


def test_a_frame_or_file_from_before_schema_2_2_gets_the_attribution_columns_filled(tmp_path, frame):
    old = frame.drop(columns=["cost", "collision_cause", "ego_responsible", "collision_vehicle"])
    path = tmp_path / "old.mcap"
    export_mcap(old, path, "ds")
    back, _ = import_mcap(path)
    assert back["cost"].tolist() == old["rule_violation"].astype(float).tolist()
    assert back["collision_cause"].tolist() == ["unknown" if c else "none" for c in old["collision"]]
    assert back["ego_responsible"].isna().all() and (back["collision_vehicle"] == -1).all()
    write_by_hand(tmp_path / "hand.mcap", [good_record()])  # a message without the 2.2 fields
    assert import_mcap(tmp_path / "hand.mcap")[0]["collision_cause"].tolist() == ["none"]


def test_messages_of_schema_1_with_obs_fields_import_under_the_new_names(tmp_path):
    old = good_record()
    old["obs"], old["next_obs"] = old.pop("state"), old.pop("next_state")
    path = tmp_path / "old.mcap"
    write_by_hand(path, [old, {**old, "step": 1}])
    frame, _ = import_mcap(path)
    assert list(frame.columns) == list(COLUMNS) and "obs" not in frame.columns
    assert list(frame["next_state"].iloc[1]) == [1.0] * 20


def test_an_mcap_with_unknown_responsibility_imports_as_a_valid_version(tmp_path, frame):
    from safelane.datasets.mcap_versions import import_mcap_version
    from safelane.datasets.store import DatasetStore
    from safelane.datasets.validate import validate

    path = tmp_path / "old.mcap"
    export_mcap(frame.drop(columns=["cost", "collision_cause", "ego_responsible", "collision_vehicle"]), path,
                "ds")
    store = DatasetStore(tmp_path / "store")
    version = import_mcap_version(store, "imported", path)
    assert validate(store, version) == []
    table = store.read_table(version)
    assert table.column("ego_responsible").null_count == len(frame)
