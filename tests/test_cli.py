"""The command line as a user runs it (in-process through cli.main): stdout, stderr and exit codes."""

import json
from pathlib import Path

import pytest

from .conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[1]




def test_simulate_json():
    r = cli("simulate", "--episodes", "12", "--num-envs", "4", "--traffic", "5:15", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["overall"]["episodes"] == 12
    assert [d["label"] for d in report["densities"]][0] == "5-9"
    assert report["config"]["highway"]["traffic"]["count_max"] == 15


def test_simulate_table():
    r = cli("simulate", "--episodes", "8", "--num-envs", "8", "--policy", "random")
    assert r.returncode == 0, r.stderr
    assert "collisions" in r.stdout and "policy=random" in r.stdout


@pytest.mark.parametrize("args", [
    ("simulate", "--episodes", "0"),
    ("simulate", "--num-envs", "-2"),
    ("simulate", "--traffic", "5"),
    ("simulate", "--traffic", "9:3"),
    ("simulate", "--traffic", "5:999"),
    ("simulate", "--policy", "greedy"),
    ("simulate", "--episodes", "nan"),
    ("frobnicate",),
])
def test_bad_input_is_one_line_and_exit_2(args):
    r = cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "error" in lines[0] and "Traceback" not in r.stderr


def test_help_explains_commands():
    r = cli("simulate", "--help")
    assert r.returncode == 0
    assert "--traffic" in r.stdout and "Wilson" in r.stdout


def test_iterate_refuses_too_few_evaluation_episodes_before_any_work(tmp_path):
    from .conftest import run_cli

    r = run_cli("iterate", "--run-dir", tmp_path / "it", "--eval-episodes", "2", "--no-progress")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "safelane iterate: error: eval_episodes must be >= the number of densities (5), got 2"]
    assert not (tmp_path / "it").exists()
