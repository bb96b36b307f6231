"""Run directories in real processes: one process at a time, one command per directory.

A second process on a directory another one works in is refused in one line (a lock the kernel drops
when its holder dies, SIGKILL included); a command pointed at another command's run directory is
refused before it writes anything, so the run it holds still evaluates, records and resumes.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ROOT, assert_one_line_error, built_once, cli, tree
from .test_store_seams import resume, start_stopped

pytestmark = pytest.mark.slow

TRAIN = ("train-agent", "--safety", "handcrafted", "--episodes", "4", "--eval-every", "2", "--eval-episodes",
         "2", "--checkpoint-every", "50", "--no-progress")
FIT = ("--history", "4", "--horizon", "2", "--max-epochs", "1", "--hidden", "8", "--no-progress")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """A finished train-agent run, a store, a fit-rnn run and an evaluation, made once."""
    return built_once(tmp_path_factory, "runs", make_runs)


def make_runs(w: Path) -> None:
    steps = [(*TRAIN, "--run-dir", w / "agent"),
             ("collect", "--policy", "rule", "--episodes", "8", "--num-envs", "4", "--dataset", "d",
              "--store", w / "store", "--no-progress"),
             ("fit-rnn", "--dataset", "d@v1", "--store", w / "store", "--run-dir", w / "fit", *FIT),
             ("evaluate", "--agent", w / "agent", "--episodes", "5", "--out", w / "eval", "--no-progress")]
    for args in steps:
        r = cli(*args)
        assert r.returncode == 0, (args, r.stderr)


@pytest.fixture
def world(runs, tmp_path) -> Path:
    copy = tmp_path / "w"
    shutil.copytree(runs, copy)
    return copy


# --- 8. one process at a time ------------------------------------------------------------------------

EXTEND = (*TRAIN[:4], "8", *TRAIN[5:])


def test_a_second_resume_of_a_working_run_is_refused_in_one_line(world):
    first = start_stopped(*EXTEND, "--run-dir", world / "agent", "--resume", stop_at="train:step:3")
    try:
        line = assert_one_line_error(cli(*EXTEND, "--run-dir", world / "agent", "--resume"))
        assert "in use by process" in line and str(first.pid) in line
    finally:
        done = resume(first)
    assert done.returncode == 0, done.stderr
    assert evaluates(world)


def evaluates(world: Path) -> bool:
    """Whether the world's agent still evaluates."""
    r = cli("evaluate", "--agent", world / "agent", "--episodes", "5", "--out", world / "eval2",
            "--no-progress")
    assert r.returncode == 0, r.stderr
    return True


def test_a_lock_dies_with_its_process(world):
    first = start_stopped(*EXTEND, "--run-dir", world / "agent", "--resume", stop_at="train:step:3")
    first.kill()
    first.wait()
    assert first.returncode == -signal.SIGKILL
    r = cli(*EXTEND, "--run-dir", world / "agent", "--resume")
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("round_", range(2))
def test_two_resumes_racing_leave_one_consistent_run(world, round_):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAFELANE_")}
    procs = [subprocess.Popen([sys.executable, str(ROOT / "cli.py"), *map(str, EXTEND), "--run-dir",
                               str(world / "agent"), "--resume"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    results = [(p, *p.communicate(timeout=600)) for p in procs]
    for p, _, err in results:
        assert "Traceback" not in err, err
        assert p.returncode == 0 or (p.returncode == 2 and "in use by process" in err), err
    assert any(p.returncode == 0 for p, _, _ in results)
    r = cli(*EXTEND, "--run-dir", world / "agent", "--resume")    # done already, or finishes: consistent
    assert r.returncode == 0, r.stderr
    assert evaluates(world)


def test_a_second_fit_into_a_working_fit_directory_is_refused(world):
    args = ("fit-rnn", "--dataset", "d@v1", "--store", world / "store", "--run-dir", world / "fit2", *FIT)
    first = start_stopped(*args, stop_at="fit:trained")
    try:
        line = assert_one_line_error(cli(*args))
        assert "in use by process" in line
    finally:
        done = resume(first)
    assert done.returncode == 0, done.stderr


# --- 9. one command per directory --------------------------------------------------------------------

INTRUDERS = {  # name -> (the intruding command line, the directory of the world it points at)
    "fit-rnn-into-agent": (("fit-rnn", "--dataset", "d@v1", "--store", "{w}/store", "--run-dir",
                            "{w}/agent", *FIT), "agent"),
    "train-into-fit": ((*TRAIN, "--run-dir", "{w}/fit"), "fit"),
    "train-into-eval": ((*TRAIN, "--run-dir", "{w}/eval"), "eval"),
    "evaluate-into-agent": (("evaluate", "--policy", "rule", "--episodes", "5", "--out", "{w}/agent",
                             "--no-progress"), "agent"),
    "evaluate-into-fit": (("evaluate", "--policy", "rule", "--episodes", "5", "--out", "{w}/fit",
                           "--no-progress"), "fit"),
    "report-into-fit": (("predictor-report", "--predictor", "{w}/fit/predictor.safetensors", "--dataset",
                         "d@v1", "--store", "{w}/store", "--out", "{w}/fit"), "fit"),
    "report-into-agent": (("predictor-report", "--predictor", "{w}/fit/predictor.safetensors", "--dataset",
                           "d@v1", "--store", "{w}/store", "--out", "{w}/agent"), "agent"),
    "record-into-agent": (("record", "--policy", "rule", "--episodes", "1", "--out", "{w}/agent"), "agent"),
    "iterate-into-agent": (("iterate", "--iterations", "1", "--episodes-per-iteration", "2",
                            "--collect-episodes", "4", "--fit-epochs", "1", "--eval-episodes", "5",
                            "--no-progress", "--run-dir", "{w}/agent"), "agent"),
    "reproduce-into-fit": (("reproduce", "--episodes", "2", "--collect-episodes", "4", "--eval-episodes", "2",
                            "--seeds", "1", "--no-progress", "--out", "{w}/fit"), "fit"),
}


@pytest.mark.parametrize("legacy", [False, True], ids=["recorded", "made-before-the-record"])
@pytest.mark.parametrize("name", list(INTRUDERS))
def test_a_command_refuses_another_commands_run_directory(world, name, legacy):
    args, target = INTRUDERS[name]
    if legacy:                                           # a run made before owners were recorded
        (world / target / ".safelane-run.json").unlink()
    before = tree(world / target)
    line = assert_one_line_error(cli(*(str(a).format(w=world) for a in args)))
    assert "holds a" in line and "run" in line
    assert tree(world / target) == before
    if not legacy:                  # the run it pointed at still works (the same code for both variants)
        assert evaluates(world)
        r = cli(*EXTEND[:4], "6", *EXTEND[5:], "--run-dir", world / "agent", "--resume")
        assert r.returncode == 0, r.stderr


def test_bad_input_into_a_new_directory_leaves_no_directory(world):
    target = world / "new" / "deeper"
    line = assert_one_line_error(cli("fit-rnn", "--dataset", "nope@v1", "--store", world / "store",
                                     "--run-dir", target, *FIT))
    assert "nope" in line and not (world / "new").exists()
