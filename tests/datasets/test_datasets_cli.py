"""collect and the datasets commands through the CLI, including the exact MCAP round trip."""

import json
from pathlib import Path

import pytest

from ..conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[2]




def test_collect_inspect_and_mcap_round_trip(tmp_path):
    store = ["--store", str(tmp_path / "store")]
    r = cli("collect", "--policy", "rule", "--episodes", "6", "--dataset", "rollouts", "--num-envs", "3",
            *store)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "rollouts@v1"
    r = cli("collect", "--policy", "rule", "--episodes", "4", "--dataset", "rollouts", "--seed", "9",
            "--parent", "rollouts@v1", "--epsilon", "0.2", *store)
    assert r.stdout.strip() == "rollouts@v2", r.stderr
    listing = cli("datasets", "list", *store).stdout.splitlines()
    assert [line.split("\t")[0] for line in listing] == ["rollouts@v1", "rollouts@v2"]
    show = json.loads(cli("datasets", "show", "rollouts", "--json", *store).stdout)
    assert show["id"] == "rollouts@v2" and show["parents"] == ["rollouts@v1"] and show["episodes"] == 10
    assert "  lineage  rollouts@v2 <- rollouts@v1\n" in cli("datasets", "show", "rollouts", *store).stdout
    assert cli("datasets", "validate", "rollouts@v2", *store).returncode == 0
    d = json.loads(cli("datasets", "diff", "rollouts@v1", "rollouts@v2", "--json", *store).stdout)
    assert d["files_shared"] == 1 and d["episodes"] == [6, 10]

    mcap = tmp_path / "drive.mcap"
    r = cli("datasets", "export-mcap", "rollouts@v1", "--out", str(mcap), *store)
    assert r.returncode == 0, r.stderr
    r = cli("datasets", "import-mcap", str(mcap), "--dataset", "copy", *store)
    assert r.returncode == 0 and r.stdout.strip() == "copy@v1", r.stderr
    original = json.loads(cli("datasets", "show", "rollouts@v1", "--json", *store).stdout)
    copy = json.loads(cli("datasets", "show", "copy", "--json", *store).stdout)
    # exact round trip: the re-encoded Parquet file is byte-identical (same content hash)
    assert [f["sha256"] for f in copy["files"]] == [f["sha256"] for f in original["files"]]
    assert copy["provenance"]["source_dataset"] == "rollouts@v1"
    two = str(tmp_path / "two.mcap")
    r = cli("datasets", "export-mcap", "rollouts@v1", "--episodes", "0,3", "--out", two, *store)
    assert r.returncode == 0 and "steps of rollouts@v1" in r.stdout


def test_validate_reports_a_corrupt_file_with_exit_1(tmp_path):
    store = ["--store", str(tmp_path)]
    assert cli("collect", "--policy", "rule", "--episodes", "3", "--dataset", "r", *store).returncode == 0
    parquet = next((tmp_path / "r" / "files").glob("*.parquet"))
    data = bytearray(parquet.read_bytes())
    data[100] ^= 0xFF
    parquet.write_bytes(bytes(data))
    r = cli("datasets", "validate", "r", *store)
    assert r.returncode == 1 and "sha256 mismatch" in r.stdout
    r = cli("datasets", "export-mcap", "r", "--out", str(tmp_path / "x.mcap"), *store)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_foxglove_export_has_transforms_real_times_a_layout_and_predictions(tmp_path):
    from datetime import datetime

    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap.reader import make_reader

    from safelane.datasets.mcap import PREDICTED_TOPIC, SCENE_TOPIC, STEP_TOPIC, TF_TOPIC
    from safelane.datasets.store import DatasetStore
    from safelane.training.runtime.configs import FitConfig
    from safelane.training.stages.fitting import fit_rnn

    from ..conftest import publish

    store = DatasetStore(tmp_path / "store")
    publish(store, "roll", 12, seed=0)             # created 2026-01-01T00:00:00+00:00
    fit = fit_rnn(FitConfig("roll", hidden=8, max_epochs=1), store, tmp_path / "fit", progress=False)
    out, layout = tmp_path / "drive.mcap", tmp_path / "layout.json"
    r = cli("datasets", "export-mcap", "roll@v1", "--episodes", "0,1", "--out", out, "--layout", layout,
            "--predictor", fit.artifact, "--store", tmp_path / "store", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["layout"] == str(layout)
    by_topic: dict[str, list] = {}
    with open(out, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(message)
    steps = [json.loads(m.data) for m in by_topic[STEP_TOPIC]]
    start = int(datetime.fromisoformat("2026-01-01T00:00:00+00:00").timestamp()) * 10**9
    assert [m.log_time for m in by_topic[TF_TOPIC]] == [start + i * 10**9 for i in range(len(steps))]
    transforms = [FrameTransform.FromString(m.data) for m in by_topic[TF_TOPIC]]
    assert {(t.parent_frame_id, t.child_frame_id) for t in transforms} == {("world", "ego")}
    for i in range(1, len(steps)):                 # x = distance driven in the episode, from 0 at its start
        same = steps[i]["episode_id"] == steps[i - 1]["episode_id"]
        want = transforms[i - 1].translation.x + steps[i - 1]["ego_v"] if same else 0.0
        assert transforms[i].translation.x == pytest.approx(want, rel=1e-6, abs=1e-6)
    ghosts = [SceneUpdate.FromString(m.data).entities[0] for m in by_topic[PREDICTED_TOPIC]]
    assert len(ghosts) == len(steps) and all(len(e.cubes) >= 5 and e.frame_id == "ego" for e in ghosts)
    scene = SceneUpdate.FromString(by_topic[SCENE_TOPIC][0].data).entities[0]
    assert scene.timestamp.seconds == start // 10**9
    doc = json.loads(layout.read_text())
    panels = doc["configById"]
    assert set(panels["3D!scene"]["topics"]) == {SCENE_TOPIC, PREDICTED_TOPIC}
    plotted = [p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]]
    assert plotted and all(p.startswith(STEP_TOPIC + ".") for p in plotted)
    assert panels["RawMessages!step"]["topicPath"] == STEP_TOPIC

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(panels)

    r = cli("datasets", "import-mcap", out, "--dataset", "back", "--store", tmp_path / "store")
    assert r.returncode == 0, r.stderr
    back = store.manifest(store.resolve("back")).provenance
    assert back["source_provenance"] == store.manifest(store.resolve("roll@v1")).provenance
    assert back["highway"] == back["source_provenance"]["highway"]


def test_export_start_time_must_be_iso_8601(tmp_path):
    from safelane.datasets.store import DatasetStore

    from ..conftest import publish

    publish(DatasetStore(tmp_path / "store"), "roll", 2, seed=0)
    r = cli("datasets", "export-mcap", "roll", "--out", tmp_path / "x.mcap", "--start-time", "yesterday",
            "--store", tmp_path / "store")
    assert r.returncode == 2 and "ISO 8601" in r.stderr and not (tmp_path / "x.mcap").exists()
