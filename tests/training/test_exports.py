"""Exports offline-RL code loads: Minari (read back with minari itself) and D4RL-style HDF5."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from safelane.core.definitions import COLLISION_CAUSES
from safelane.datasets.store import DatasetStore
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states

from ..conftest import run_cli, run_docs_section

h5py = pytest.importorskip("h5py")
minari = pytest.importorskip("minari")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("exports") / "store"
    r = run_cli("collect", "--policy", "rule", "--episodes", "5", "--dataset", "roll", "--num-envs", "3",
                "--epsilon", "0.3", "--store", root)
    assert r.returncode == 0, r.stderr
    return DatasetStore(root)


def by_episode(frame):
    return {int(e): g.sort_values("step") for e, g in frame.groupby("episode_id")}


def test_minari_loads_the_export_with_the_version_s_episodes(store, tmp_path, monkeypatch):
    out = tmp_path / "minari"
    r = run_cli("datasets", "export", "roll@v1", "--format", "minari", "--out", out, "--store", store.root,
                "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["dataset_id"] == "safelane/roll-v1"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out))
    dataset = minari.load_dataset("safelane/roll-v1")
    episodes = by_episode(store.read_pandas("roll@v1"))
    assert dataset.total_episodes == len(episodes) == 5
    assert dataset.total_steps == sum(len(g) for g in episodes.values())
    for loaded, (_, rows) in zip(dataset.iterate_episodes(), sorted(episodes.items()), strict=True):
        assert len(loaded.rewards) == len(rows)
        np.testing.assert_allclose(loaded.rewards, rows["reward"].to_numpy(), rtol=1e-6)
        np.testing.assert_array_equal(loaded.actions, rows["action"].to_numpy())
        states = np.stack([*rows["state"].to_numpy(), rows["next_state"].to_numpy()[-1]])
        np.testing.assert_array_equal(loaded.infos["state"], states)  # physical, beside the observations
        np.testing.assert_array_equal(loaded.observations, normalize_states(states, HighwayConfig())
                                      .astype(np.float32))
        assert loaded.terminations[-1] or loaded.truncations[-1]
        np.testing.assert_array_equal(loaded.infos["override"][1:], rows["override"].to_numpy())
        collided = rows["collision"].to_numpy().astype(np.float32)
        np.testing.assert_array_equal(loaded.infos["costs"][1:],
                                      np.maximum(rows["cost"].to_numpy(), collided))
        codes = [COLLISION_CAUSES.index(c) for c in rows["collision_cause"]]
        np.testing.assert_array_equal(loaded.infos["collision_cause"][1:], codes)
        responsible = (rows["ego_responsible"] == True).to_numpy()  # noqa: E712 - nulls are not True
        np.testing.assert_array_equal(loaded.infos["ego_responsible"][1:] == 1, responsible)
        assert next(iter(dataset.storage.get_episode_metadata([loaded.id])))["seed"] == rows["seed"].iloc[0]
        assert dataset.observation_space.contains(loaded.observations[0])
    r = run_cli("datasets", "export", "roll@v1", "--format", "minari", "--out", out, "--store", store.root)
    assert r.returncode == 2 and "already holds" in r.stderr


def test_the_minari_export_recovers_the_env_it_came_from(store, tmp_path, monkeypatch):
    """A relative --out works (the README's form), and recover_environment() makes the data's env."""
    monkeypatch.chdir(tmp_path)
    r = run_cli("datasets", "export", "roll@v1", "--format", "minari", "--out", "runs/minari", "--store",
                store.root)
    assert r.returncode == 0, r.stderr
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "runs" / "minari"))
    dataset = minari.load_dataset("safelane/roll-v1")
    env = dataset.recover_environment()
    assert env.spec.id == "safelane/Highway-v0" and env.spec.max_episode_steps == 200
    assert env.unwrapped.config == store.manifest("roll@v1").highway()
    first = next(dataset.iterate_episodes())
    seed = next(iter(dataset.storage.get_episode_metadata([first.id])))["seed"]
    obs, _ = env.reset(seed=int(seed))
    np.testing.assert_allclose(obs, first.observations[0], rtol=1e-6, atol=1e-6)  # the recorded start


def test_a_failed_export_leaves_no_directory(store, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = run_cli("datasets", "export", "roll@v1", "--format", "minari", "--episodes", "99", "--out",
                "runs/minari", "--store", store.root)
    assert r.returncode == 2 and "no episode 99" in r.stderr
    assert not (tmp_path / "runs").exists()


def test_d4rl_hdf5_arrays_equal_the_parquet_columns(store, tmp_path):
    path = tmp_path / "roll.hdf5"
    r = run_cli("datasets", "export", "roll", "--format", "d4rl-hdf5", "--out", path, "--store", store.root)
    assert r.returncode == 0, r.stderr
    frame = store.read_pandas("roll@v1").sort_values(["episode_id", "step"])
    with h5py.File(path, "r") as f:
        for key, column in (("observations", "state"), ("next_observations", "next_state")):
            physical = np.stack(frame[column].to_numpy())
            np.testing.assert_array_equal(f["infos"][column][:], physical)
            normalized = normalize_states(physical, HighwayConfig()).astype(np.float32)
            np.testing.assert_array_equal(f[key][:], normalized)
        np.testing.assert_array_equal(f["seed"][:], frame["seed"].to_numpy())
        assert "normalized" in f.attrs["observation_units"]
        assert HighwayConfig.from_dict(json.loads(f.attrs["highway"])) == HighwayConfig()
        np.testing.assert_array_equal(f["actions"][:], frame["action"].to_numpy())
        np.testing.assert_array_equal(f["rewards"][:], frame["reward"].to_numpy())
        np.testing.assert_array_equal(f["terminals"][:], frame["terminated"].to_numpy())
        np.testing.assert_array_equal(f["timeouts"][:], frame["truncated"].to_numpy())
        for name in ("cost", "override", "rule_violation", "collision", "policy_action"):
            np.testing.assert_array_equal(f["infos"][name][:], frame[name].to_numpy())
        assert f.attrs["dataset_id"] == "roll@v1"
        assert json.loads(f.attrs["provenance"])["policy"] == "rule"


DSRL_KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")
"""What DSRL's ``get_dataset`` asserts an HDF5 file holds (and OSRL's datasets read)."""


@pytest.mark.parametrize("costs", ["rule+collision", "rule", "collision"])
def test_the_hdf5_file_is_dsrl_s_layout_with_the_cost_it_names(store, tmp_path, costs):
    path = tmp_path / "safe.hdf5"
    r = run_cli("datasets", "export", "roll", "--format", "d4rl-hdf5", "--costs", costs, "--out", path,
                "--store", store.root)
    assert r.returncode == 0, r.stderr
    frame = store.read_pandas("roll@v1").sort_values(["episode_id", "step"])
    rule, collision = frame["cost"].to_numpy(), frame["collision"].to_numpy().astype(np.float32)
    expected = {"rule": rule, "collision": collision, "rule+collision": np.maximum(rule, collision)}[costs]
    with h5py.File(path, "r") as f:
        n = len(f["observations"])
        assert all(k in f for k in DSRL_KEYS) and f["observations"].shape == (n, 20)
        assert {f[k].shape for k in ("actions", "rewards", "costs", "terminals", "timeouts")} == {(n,)}
        np.testing.assert_array_equal(f["costs"][:], expected)
        assert f["costs"].dtype == np.float32 and f.attrs["cost_definition"].startswith(f"{costs}: ")
        assert (f.attrs["action_space"], int(f.attrs["action_size"])) == ("Discrete(8)", 8)
        assert json.loads(f.attrs["action_meanings"])[:3] == ["maintain", "accelerate", "brake"]
        causes = json.loads(f.attrs["collision_causes"])
        names = [causes[c] if c >= 0 else "unknown" for c in f["infos/collision_cause"][:]]
        assert names == frame["collision_cause"].tolist()
        responsible = f["infos/ego_responsible"][:]
        assert set(responsible[frame["collision"].to_numpy()]) <= {0, 1}
        np.testing.assert_array_equal(responsible == 1, (frame["ego_responsible"] == True).to_numpy())  # noqa: E712
    r = run_cli("datasets", "export", "roll", "--format", "flat", "--costs", "rule", "--out",
                tmp_path / "f.parquet", "--store", store.root)
    assert r.returncode == 2 and "--costs is for the formats that write costs" in r.stderr
    r = run_cli("datasets", "export", "roll", "--format", "d4rl-hdf5", "--costs", "speed", "--out", path,
                "--store", store.root)
    assert r.returncode == 2 and "costs must be one of rule+collision, rule, collision" in r.stderr


def test_the_safe_offline_example_runs_as_written_and_d3rlpy_takes_the_action_space_from_the_file(
        tmp_path, monkeypatch):
    pytest.importorskip("d3rlpy")
    monkeypatch.chdir(tmp_path)
    scope = run_docs_section("datasets.md", "## Minari, D4RL-style HDF5", "## The episode index")
    used = set(scope["data"]["actions"].tolist())
    assert scope["dataset"].dataset_info.action_size == 8 > max(used) + 1  # inferred, it would be fewer
    assert scope["data"]["costs"].dtype == np.float32


def test_some_episodes_and_bad_targets(store, tmp_path):
    path = tmp_path / "two.hdf5"
    r = run_cli("datasets", "export", "roll", "--format", "d4rl-hdf5", "--episodes", "1,3", "--out", path,
                "--store", store.root)
    assert r.returncode == 0, r.stderr
    with h5py.File(path, "r") as f:
        assert sorted(set(f["episode_id"][:].tolist())) == [1, 3]
    r = run_cli("datasets", "export", "roll", "--format", "d4rl-hdf5", "--out", tmp_path,
                "--store", store.root)
    assert r.returncode == 2 and "is a directory" in r.stderr
    assert list(tmp_path.glob(".*.tmp")) == []


@pytest.mark.slow  # a d3rlpy fit of 20,000 steps: one to three minutes
def test_a_policy_cloned_offline_from_the_export_drives_like_the_rule_policy(tmp_path):
    """The issue's deployment figure, by benchmarks/offline_bc.py as RESULTS.md runs it (one clone)."""
    pytest.importorskip("d3rlpy")
    root = Path(__file__).resolve().parents[2]
    command = [sys.executable, str(root / "benchmarks" / "offline_bc.py"), "--out", str(tmp_path),
               "--bc-seeds", "1", "--gym-episodes", "5"]
    r = subprocess.run(command, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads((tmp_path / "offline_bc.json").read_text())
    (clone,) = report["clones"]
    assert report["rule"]["episodes"] == clone["episodes"] == 200
    assert clone["return_within_10pct"] and clone["collision_intervals_overlap"], (report["rule"], clone)
    assert clone["recovered_env"]["env"] == "safelane/Highway-v0"
