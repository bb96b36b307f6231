"""A mistyped command line gets the closest name back; underscores read as dashes; a closed pipe is quiet."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("args", "hint"), [
    (("trian-agent",), "did you mean train-agent?"),
    (("datasets", "shwo"), "did you mean show?"),
    (("train-agent", "--run-dir", "x", "--episods", "5"), "did you mean --episodes?"),
    (("fit-rnn", "--dataset", "d", "--cell", "gur"), "did you mean gru?"),
    (("train-agent", "--run-dir", "x", "--lr", "5"), "did you mean --ddqn.lr?"),
])
def test_a_mistyped_name_gets_the_closest_one(args, hint):
    r = cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and hint in lines[0], r.stderr


def test_nothing_close_suggests_nothing():
    r = cli("xyzzy")
    assert r.returncode == 2 and "did you mean" not in r.stderr and "choose from" in r.stderr


def test_a_mistyped_dataset_gets_the_closest_one(rollout_store):
    r = cli("datasets", "show", "rol@v1", "--store", rollout_store)
    assert r.returncode == 2
    assert r.stderr.strip().endswith("unknown dataset 'rol' in store " f"{rollout_store}; did you mean roll?")


def test_underscores_are_read_as_dashes(rollout_store):
    assert cli("fit_rnn", "--help").returncode == 0
    assert cli("datasets", "export_mcap", "--help").returncode == 0
    r = cli("simulate", "--episodes", "4", "--num_envs", "4", "--traffic", "5:9", "--json")
    assert r.returncode == 0, r.stderr
    r = cli("datasets", "list", "--store", rollout_store, "--json")
    assert r.returncode == 0 and "roll@v1" in r.stdout


def test_none_is_spelled_none_in_help_and_accepted():
    from safelane import cli as entry

    for name in entry.COMMANDS:
        text = cli(*name.split(), "--help").stdout
        assert "None" not in text, name
    assert "{gru,lstm,none}" in cli("fit-rnn", "--help").stdout
    from safelane.core.options import parse_command
    from safelane.training.fit_rnn import COMMAND

    config, _ = parse_command("fit-rnn", COMMAND, ["--dataset", "d", "--run-dir", "r", "--cell", "none"])
    assert config.fit.cell is None


@pytest.mark.parametrize("args", [("datasets", "episodes", "roll@v1", "--json"), ("datasets", "list")])
def test_a_closed_pipe_ends_quietly(rollout_store, args):
    """The reader goes away before the output is written (``| head`` after its lines)."""
    read, write = os.pipe()
    os.close(read)
    proc = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args, "--store", str(rollout_store)],
                          stdout=write, stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=120)
    os.close(write)
    assert proc.returncode == 141 and proc.stderr == ""


def test_a_bad_value_names_its_field_as_the_option_does():
    r = cli("train-agent", "--run-dir", "x", "--ddqn.lr", "5")
    assert r.returncode == 2
    assert r.stderr.strip() == "safelane train-agent: error: ddqn.lr must be in (0, 1], got 5.0"
