"""Run-directory claims: one command per directory, one holder at a time, nothing left by a refusal."""

import json
import os
import subprocess
import sys

import pytest

from safelane.core.errors import ConfigError
from safelane.core.rundirs import LOCK_FILE, OWNER_FILE, claim_run_dir, owner_of


def test_a_claim_records_its_command_and_another_command_is_refused(tmp_path):
    run = tmp_path / "a" / "run"
    with claim_run_dir(run, "train-agent") as got:
        assert got == run and owner_of(run) == "train-agent"
        (run / "metrics.csv").write_text("x\n")
    assert json.loads((run / OWNER_FILE).read_text())["command"] == "train-agent"
    with claim_run_dir(run, "train-agent"):          # the same command again (a resume) is fine
        pass
    with pytest.raises(ConfigError, match="holds a run of train-agent; fit-rnn makes its own"):
        with claim_run_dir(run, "fit-rnn"):
            pass


def test_a_directory_made_before_the_record_is_recognised_by_its_files(tmp_path):
    (tmp_path / "fit").mkdir()
    (tmp_path / "fit" / "predictor.safetensors").write_bytes(b"")
    (tmp_path / "fit" / "report.json").write_text("{}")
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "report.json").write_text("{}")
    assert owner_of(tmp_path / "fit") == "fit-rnn" and owner_of(tmp_path / "rep") == "predictor-report"
    assert owner_of(tmp_path / "fresh") is None


def test_a_held_directory_is_refused_naming_its_holder(tmp_path):
    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from safelane.core.rundirs import claim_run_dir\n"
        f"with claim_run_dir({str(run)!r}, 'train-agent'):\n"
        "    print('held', flush=True); time.sleep(60)")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ConfigError, match=f"in use by process {holder.pid}; wait for it"):
            with claim_run_dir(run, "train-agent"):
                pass
    finally:
        holder.kill()
        holder.wait()
    with claim_run_dir(run, "train-agent"):          # the kernel dropped the dead holder's lock
        pass
    assert (run / LOCK_FILE).read_bytes() == b""      # never written: a refused claim changes no file


def test_a_failed_command_leaves_nothing_it_created(tmp_path):
    run = tmp_path / "new" / "deeper"
    with pytest.raises(ConfigError, match="bad input"):
        with claim_run_dir(run, "fit-rnn"):
            raise ConfigError("bad input")
    assert not (tmp_path / "new").exists()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "mine.txt").write_text("x")
    with pytest.raises(ConfigError):
        with claim_run_dir(tmp_path / "old", "evaluate"):
            raise ConfigError("bad input")
    assert sorted(os.listdir(tmp_path / "old")) == ["mine.txt"]


def test_an_edited_record_is_one_line(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / OWNER_FILE).write_text("[1, 2]")
    with pytest.raises(ConfigError, match="is not a run-directory record"):
        owner_of(tmp_path / "run")
    assert not (tmp_path / "run" / LOCK_FILE).exists()
