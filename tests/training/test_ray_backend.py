"""collect / evaluate on Ray workers: the same bytes and rows as inline for any worker count, a killed
worker retried, a worker that keeps dying publishing nothing, bad Ray addresses refused."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from safelane.datasets.store import DatasetStore
from safelane.training.runtime.backend import ShardProgress, check_ray_address, map_shards, plan_shards
from safelane.training.runtime.configs import BackendConfig
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[2]
COLLECT = ("collect", "--dataset", "r", "--episodes", "10", "--episodes-per-shard", "4", "--num-envs", "2",
           "--epsilon", "0.2", "--no-progress")


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    """A tiny handcrafted (shielded) train-agent run."""
    run_dir = tmp_path_factory.mktemp("agent") / "run"
    result = run_cli("train-agent", "--episodes", "3", "--safety", "handcrafted", "--run-dir", run_dir,
                     "--no-progress")
    assert result.returncode == 0, result.stderr
    return run_dir


def collected(store_root, *extra) -> dict:
    """Collect with ``extra`` options; the manifest without its provenance and creation time."""
    result = run_cli(*COLLECT, "--store", store_root, *extra)
    assert result.returncode == 0, result.stderr
    manifest = json.loads(DatasetStore(store_root).manifest("r@v1").to_json())
    return {k: v for k, v in manifest.items() if k not in ("provenance", "created_at")}


def test_shards_do_not_depend_on_anything_but_their_plan():
    shards = plan_shards(10, 4, 2, 100)
    assert [(s.index, s.first_episode, s.episodes, s.seed) for s in shards] == \
        [(0, 0, 4, 100), (1, 4, 4, 102), (2, 8, 2, 104)]
    assert map_shards(BackendConfig(), lambda: 10, lambda base, s: base + s.index, shards) == [10, 11, 12]


class _Counting:
    """A worker state whose work reports one "episode" per unit of its shard."""

    def __init__(self, on_episode) -> None:
        self.on_episode = on_episode

    def work(self, shard):
        for _ in range(shard.episodes):
            if self.on_episode is not None:
                self.on_episode(shard.index)
        return shard.episodes


def _count(state: _Counting, shard):
    return state.work(shard)


@pytest.mark.parametrize("backend", ["inline", pytest.param("ray", marks=pytest.mark.slow)])
def test_progress_counts_every_episode_once_on_either_backend(backend, request):
    """Inline, each episode reports as it ends; on Ray, each shard when it returns: never both."""
    if backend == "ray":
        request.getfixturevalue("ray_runtime")
    shards = plan_shards(10, 4, 2, 100)
    episodes, shard_episodes = [], []
    hooks = ShardProgress(on_episode=episodes.append, on_shard=lambda s, n: shard_episodes.append(n))
    assert map_shards(BackendConfig(backend=backend), _Counting, _count, shards, progress=hooks) == [4, 4, 2]
    assert (len(episodes), sum(shard_episodes)) == ((10, 0) if backend == "inline" else (0, 10))


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_a_collected_version_has_the_same_bytes_inline_and_on_1_or_2_ray_workers(tmp_path, agent,
                                                                                  ray_runtime):
    inline = collected(tmp_path / "inline", "--agent", agent)
    assert len(inline["files"]) == 3  # one data file per shard
    for workers in (1, 2):
        assert collected(tmp_path / f"ray{workers}", "--agent", agent, "--backend", "ray",
                         "--workers", workers) == inline


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_ray_workers_write_to_an_s3_store_the_bytes_of_a_local_inline_collect(tmp_path, bucket, ray_runtime):
    local = collected(tmp_path / "local", "--policy", "rule")
    assert collected(f"{bucket}/team", "--policy", "rule", "--backend", "ray", "--workers", "2") == local


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_counterfactual_labels_are_the_same_bytes_on_ray_workers(tmp_path, ray_runtime):
    labelled = ("--policy", "rule", "--counterfactual", "oracle:2", "--counterfactual-every", "3",
                "--propensity")
    inline = collected(tmp_path / "inline", *labelled)
    assert collected(tmp_path / "ray", *labelled, "--backend", "ray", "--workers", "2") == inline


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_a_worker_killed_mid_shard_is_restarted_and_its_shard_rerun(tmp_path, monkeypatch, ray_runtime):
    inline = collected(tmp_path / "inline", "--policy", "rule")
    marker = tmp_path / "killed-once"
    monkeypatch.setenv("SAFELANE_CRASH_AT", "collect:shard:2")  # SIGKILL after recording a 2nd shard
    monkeypatch.setenv("SAFELANE_CRASH_ONCE", str(marker))
    assert collected(tmp_path / "ray", "--policy", "rule", "--backend", "ray", "--workers", "1") == inline
    assert marker.exists()  # the worker was killed, and the version is still the inline one


@pytest.mark.slow
def test_a_worker_that_keeps_dying_fails_the_collect_and_publishes_nothing(tmp_path, monkeypatch,
                                                                          ray_runtime):
    monkeypatch.setenv("SAFELANE_CRASH_AT", "collect:shard")
    result = run_cli(*COLLECT, "--policy", "rule", "--store", tmp_path / "s", "--backend", "ray",
                     "--workers", "1")
    assert result.returncode != 0 and result.stdout == ""
    # Ray's own lines about the deaths come first on stderr (never on stdout); the error is one line
    assert "Ray worker died" in result.stderr.strip().splitlines()[-1]
    assert DatasetStore(tmp_path / "s").versions("r") == []


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_evaluation_rows_are_the_same_inline_and_on_ray(tmp_path, agent, ray_runtime):
    args = ("evaluate", "--agent", agent, "--policy", "rule", "--episodes", "14", "--traffic", "5",
            "--traffic", "20", "--num-envs", "2", "--episodes-per-shard", "3", "--no-progress", "--json")
    rows = {}
    for backend in ("inline", "ray"):
        result = run_cli(*args, "--out", tmp_path / backend, "--backend", backend)
        assert result.returncode == 0, result.stderr
        rows[backend] = json.loads(result.stdout)
    assert rows["ray"] == rows["inline"]
    assert [r["episodes"] for r in rows["inline"]] == [7, 7, 7, 7]
    reports = [(tmp_path / b / "evaluation.md").read_text() for b in ("inline", "ray")]
    assert reports[0] == reports[1]


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_a_command_joins_a_running_cluster_with_ray_address(tmp_path, ray_runtime):
    inline = collected(tmp_path / "inline", "--policy", "rule")
    proc = subprocess.run([sys.executable, "cli.py", *COLLECT, "--policy", "rule", "--store",
                           str(tmp_path / "joined"), "--backend", "ray", "--ray-address", ray_runtime],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads(DatasetStore(tmp_path / "joined").manifest("r@v1").to_json())
    assert {k: v for k, v in manifest.items() if k not in ("provenance", "created_at")} == inline


@pytest.mark.parametrize("address, message", [
    ("127.0.0.1:1", "cannot reach the Ray cluster at 127.0.0.1:1"),
    ("no-port", "is not HOST:PORT"),
])
def test_an_unusable_ray_address_is_one_line_and_writes_nothing(tmp_path, address, message):
    result = run_cli(*COLLECT, "--policy", "rule", "--store", tmp_path / "s", "--backend", "ray",
                     "--ray-address", address)
    assert result.returncode == 2 and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_ray_address_without_the_ray_backend_is_refused():
    with pytest.raises(ValueError, match="needs backend 'ray'"):
        BackendConfig(ray_address="127.0.0.1:6379")
    with pytest.raises(ValueError, match="cannot reach"):
        check_ray_address("127.0.0.1:1", timeout_s=1.0)


def test_the_ray_backend_without_ray_installed_is_one_line(tmp_path, monkeypatch):
    import sys as _sys

    monkeypatch.setitem(_sys.modules, "ray", None)  # import ray now raises ImportError(name="ray")
    monkeypatch.delitem(_sys.modules, "safelane.training.runtime.ray_backend", raising=False)
    result = run_cli(*COLLECT, "--policy", "rule", "--store", tmp_path / "s", "--backend", "ray")
    assert result.returncode == 2 and "pip install 'safelane[scale]'" in result.stderr
    assert not (tmp_path / "s").exists()
