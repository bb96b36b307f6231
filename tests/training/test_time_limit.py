"""``train-agent --time-limit-s``: an invocation stops at its time budget, and a resume finishes the run."""

import json

import numpy as np

from ..conftest import run_cli
from .test_train_agent import SMALL, rows, small_cfg, theta


def test_a_time_limited_run_resumes_to_what_one_uninterrupted_run_gives(tmp_path):
    from safelane.training.stages.agent import train_agent

    whole = train_agent(small_cfg(), tmp_path / "whole", progress=False)
    cut = train_agent(small_cfg(time_limit_s=0.0), tmp_path / "cut", progress=False)
    assert cut.episodes_done == [0] and whole.episodes_done == [4]   # a zero budget stops before a step
    done = train_agent(small_cfg(time_limit_s=None), tmp_path / "cut", resume=True, progress=False)
    assert done.episodes_done == [4]
    np.testing.assert_array_equal(theta(tmp_path / "whole"), theta(tmp_path / "cut"))
    assert rows(tmp_path / "whole" / "metrics.csv") == rows(tmp_path / "cut" / "metrics.csv")


def test_the_option_is_on_the_command_line_and_refuses_a_negative_budget(tmp_path):
    args = ["train-agent", "--run-dir", tmp_path / "run", "--episodes", "4", "--eval-every", "2",
            "--eval-episodes", "2", "--ddqn.learning-starts", SMALL.learning_starts]
    r = run_cli(*args, "--time-limit-s", "-1")
    assert r.returncode == 2 and "time_limit_s" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()
    r = run_cli(*args, "--time-limit-s", "0", "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes_done"] == [0]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["time_limit_s"] == 0.0
