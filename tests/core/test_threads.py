"""``--threads N``: the count changes the time, never the result."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from safelane.core.errors import ConfigError
from safelane.core.threads import apply_threads

from ..conftest import run_cli

ROOT = Path(__file__).resolve().parents[2]


def _train(run_dir: Path, threads: int) -> None:
    env = {**os.environ, "NUMBA_NUM_THREADS": "2"}  # a pool of two, whatever the worker's share
    r = subprocess.run([sys.executable, "cli.py", "train-agent", "--run-dir", str(run_dir), "--episodes", "3",
                        "--num-seeds", "3", "--eval-every", "2", "--eval-episodes", "2",
                        "--ddqn.learning-starts", "50", "--threads", str(threads), "--no-progress"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr


def test_one_and_two_threads_train_the_same_agents(tmp_path):
    from safetensors.numpy import load_file

    _train(tmp_path / "one", 1)
    _train(tmp_path / "two", 2)
    for name in ("metrics.csv", "evals.csv"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
    [one] = (tmp_path / "one").glob("checkpoint-*.safetensors")
    two = tmp_path / "two" / one.name
    a, b = load_file(one), load_file(two)
    assert a.keys() == b.keys()
    assert all(a[k].tobytes() == b[k].tobytes() for k in a)
    assert a["agents.adam_steps"].min() > 0  # the agents learned, so the comparison covers the updates


def test_threads_below_one_or_above_the_pool_are_refused(tmp_path):
    import numba

    r = run_cli("train-agent", "--run-dir", tmp_path / "r", "--threads", "0")
    assert r.returncode == 2 and "--threads: must be >= 1" in r.stderr
    with pytest.raises(ConfigError, match="exceeds numba's pool"):
        apply_threads(numba.config.NUMBA_NUM_THREADS + 1)
    assert not (tmp_path / "r").exists()


def test_threads_reach_numba_torch_and_child_processes(monkeypatch):
    import numba
    import torch

    for name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.setenv(name, os.environ.get(name, "1"))  # restored after the test
    before = numba.get_num_threads(), torch.get_num_threads()
    try:
        assert apply_threads(1) == 1
        assert numba.get_num_threads() == 1 and torch.get_num_threads() == 1
        assert os.environ["OMP_NUM_THREADS"] == "1"
    finally:
        numba.set_num_threads(before[0])
        torch.set_num_threads(before[1])
