"""TensorBoard logs (train-agent, fit-rnn) read back with tensorboard's own reader, and the progress
lines printed when stderr is not a terminal."""

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from safelane.core.progress import LineProgress
from safelane.datasets.store import DatasetStore

from ..conftest import publish, run_cli

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ("--episodes", "3", "--eval-every", "2", "--eval-episodes", "1", "--ddqn.learning-starts", "50",
         "--num-seeds", "2", "--checkpoint-every", "100")


def scalars(directory):
    acc = EventAccumulator(str(directory))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_train_agent_logs_every_episode_and_evaluation_per_agent(tmp_path):
    run = tmp_path / "run"
    r = run_cli("train-agent", "--safety", "handcrafted", *TRAIN, "--run-dir", run, "--logger", "tensorboard")
    assert r.returncode == 0, r.stderr
    boards = sorted(p.name for p in (run / "tensorboard").iterdir())
    assert boards == ["handcrafted-seed0", "handcrafted-seed1"]
    logged = scalars(run / "tensorboard" / "handcrafted-seed1")
    assert [step for step, _ in logged["train/return"]] == [1, 2, 3]
    assert {"train/collision", "train/epsilon", "train/loss", "train/overrides_handcrafted",
            "eval/collision_rate", "eval/return"} <= set(logged)
    import csv

    rows = [r for r in csv.DictReader(open(run / "metrics.csv")) if r["agent"] == "1"]
    assert [v for _, v in logged["train/return"]] == pytest.approx([float(r["total_reward"]) for r in rows])
    from safelane.training.runtime.tensorboard import EVAL_TAGS, ROW_KEYS, TRAIN_TAGS

    for path, tags, prefix in (("metrics.csv", TRAIN_TAGS, "train"), ("evals.csv", EVAL_TAGS, "eval")):
        table = [r for r in csv.DictReader(open(run / path)) if r["agent"] == "1"]
        for column in table[0].keys() - ROW_KEYS:       # every signal of the CSV, each of its values
            values = [float(r[column] == "True") if r[column] in ("True", "False") else float(r[column])
                      for r in table]
            finite = [(int(r["episode"]), v) for r, v in zip(table, values, strict=True) if v == v]
            got = logged.get(tags.get(column, f"{prefix}/{column}"), [])
            assert [s for s, _ in got] == [s for s, _ in finite], column
            assert [v for _, v in got] == pytest.approx([v for _, v in finite], rel=1e-6), column
    assert "train/violations_handcrafted" in logged

    r = run_cli("train-agent", "--safety", "handcrafted", *TRAIN[2:], "--episodes", "5", "--run-dir", run,
                "--resume", "--logger", "tensorboard")                     # extended: each episode once
    assert r.returncode == 0, r.stderr
    steps = [step for step, _ in scalars(run / "tensorboard" / "handcrafted-seed0")["train/return"]]
    assert steps == [1, 2, 3, 4, 5]


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_fit_rnn_writes_lightning_s_tensorboard_events_beside_the_csv(tmp_path):
    store = DatasetStore(tmp_path / "store")
    publish(store, "roll", 16, seed=0)
    r = run_cli("fit-rnn", "--dataset", "roll", "--hidden", "8", "--max-epochs", "2",
                "--run-dir", tmp_path / "fit", "--store", tmp_path / "store", "--logger", "tensorboard")
    assert r.returncode == 0, r.stderr
    events = list((tmp_path / "fit" / "tensorboard").rglob("events.out.tfevents.*"))
    assert events
    logged = scalars(events[0].parent)
    assert "val_loss" in logged and len(logged["val_loss"]) == 2
    assert len(logged["train_epoch_loss"]) == 2            # one point per epoch, however few batches
    assert list((tmp_path / "fit" / "logs").rglob("metrics.csv"))


def test_line_progress_has_rate_eta_and_postfix():
    out = io.StringIO()
    bar = LineProgress(100, "train none", "ep", every_s=0.0, stream=out)
    bar.set_postfix(ret="-61.2")
    bar.update(25)
    line = out.getvalue().strip()
    assert line.startswith("train none: 25/100 ep (25 %), ") and "ep/s" in line and "ETA" in line
    assert line.endswith("ret=-61.2")


def test_a_command_off_a_terminal_prints_progress_lines_not_a_bar(tmp_path):
    env = {**os.environ, "SAFELANE_PROGRESS_EVERY_S": "0"}
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "simulate", "--policy", "rule",
                        "--episodes", "8", "--num-envs", "4"],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("simulate rule:")]
    assert lines and "\r" not in r.stderr and lines[-1].startswith("simulate rule: 8/8 ep (100 %)")
