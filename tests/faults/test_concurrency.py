"""Concurrent publishers in real processes: every version they make is distinct and valid."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ROOT, cli

pytestmark = pytest.mark.slow

COLLECT = [sys.executable, str(ROOT / "cli.py"), "collect", "--policy", "rule", "--episodes", "3",
           "--num-envs", "3", "--dataset", "c", "--no-progress"]


def publish_together(store: Path, extra_args: list[list[str]]) -> list[subprocess.CompletedProcess]:
    env = {k: v for k, v in os.environ.items() if k != "SAFELANE_CRASH_AT"}
    procs = [subprocess.Popen([*COLLECT, "--store", str(store), "--seed", str(10 * i), *extra],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for i, extra in enumerate(extra_args)]
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=600)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr))
    return out


def assert_all_valid(store: Path, expected_versions: int) -> None:
    from safelane.datasets.store import DatasetStore
    from safelane.datasets.validate import validate

    s = DatasetStore(store)
    assert s.versions("c") == list(range(1, expected_versions + 1))
    for v in s.versions("c"):
        assert validate(s, f"c@v{v}") == [], f"c@v{v}"


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("round_", range(3))
def test_six_plain_publishers_get_six_valid_versions(tmp_path, round_):
    results = publish_together(tmp_path / "store", [[] for _ in range(6)])
    assert all(r.returncode == 0 for r in results), [r.stderr for r in results]
    assert sorted(r.stdout.strip() for r in results) == sorted(f"c@v{i}" for i in range(1, 7))
    assert_all_valid(tmp_path / "store", 6)


@pytest.mark.parametrize("round_", range(3))
def test_children_and_plain_publishers_race_without_colliding_episodes(tmp_path, round_):
    store = tmp_path / "store"
    assert cli(*COLLECT[2:], "--store", store).returncode == 0
    results = publish_together(store, [["--parent", "c"], ["--parent", "c"], [], ["--parent", "c"], [], []])
    assert all(r.returncode == 0 for r in results), [r.stderr for r in results]
    assert_all_valid(store, 7)


def test_publishers_race_to_clean_the_same_dead_temporaries(tmp_path):
    store = tmp_path / "store"
    assert cli(*COLLECT[2:], "--store", store).returncode == 0
    gone = dead_pid()
    for i in range(200):  # what killed publishers left behind
        (store / "c" / "tmp" / f"{gone}-{i:04x}.parquet").write_bytes(b"x")
    results = publish_together(store, [[] for _ in range(6)])
    assert all(r.returncode == 0 for r in results), [r.stderr for r in results]
    assert not list((store / "c" / "tmp").iterdir())
    assert_all_valid(store, 7)
