"""The store's trust boundaries (issue 38): lost S3 replies, gc across hosts and clocks, push, slow servers.

The cases of :mod:`.test_trust_boundaries` on the store's side, driven through the real command line in
real subprocesses: the S3 cases run through a fault-injecting proxy (:mod:`.s3proxy`) in front of the
real local S3 server; the cross-host cases start the publisher in its own UTS or pid namespace
(``unshare``, as root) or give ``gc`` a clock two hours ahead. The numbers are the issue's.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import ROOT, assert_one_line_error, cli
from .s3proxy import FaultProxy, Rule

pytestmark = pytest.mark.slow

COLLECT = ("collect", "--policy", "rule", "--episodes", "8", "--num-envs", "4", "--dataset", "d",
           "--no-progress")
FIT = ("--history", "4", "--horizon", "2", "--max-epochs", "1", "--hidden", "8", "--no-progress")


# --- 3. a lost reply to the conditional manifest PUT ------------------------------------------------

@pytest.fixture
def proxy(s3_server, bucket):
    """The fault proxy in front of the test server; yields (proxy, env pointing at it, store URI)."""
    with FaultProxy(s3_server) as p:
        yield p, {"AWS_ENDPOINT_URL": p.url}, f"{bucket}/store"


def versions_of(store: str, env: dict) -> list[str]:
    r = cli("datasets", "list", "--store", store, env=env)
    assert r.returncode == 0, r.stderr
    return [line.split()[0] for line in r.stdout.splitlines() if line.strip()]


def test_a_lost_reply_to_the_manifest_create_does_not_publish_twice(proxy):
    p, env, store = proxy
    p.add(Rule("lose", method="PUT", path_part="/manifests/", header="if-none-match", times=1))
    r = cli(*COLLECT, "--store", store, env=env)
    assert r.returncode == 0 and r.stdout.strip() == "d@v1", r.stderr
    assert versions_of(store, env) == ["d@v1"]
    assert ("PUT", "lose") in {(m, a) for m, path, a in p.log if "/manifests/" in path}


def test_a_publish_whose_every_reply_is_lost_is_found_by_its_rerun(proxy):
    p, env, store = proxy
    p.add(Rule("lose", path_part="/d/manifests/v1.json"))       # the create lands; no reply reaches us
    r = cli(*COLLECT, "--store", store, env=env, timeout=300)
    line = assert_one_line_error(r)
    assert "may be published already" in line
    p.clear()
    again = cli(*COLLECT, "--store", store, env=env)
    assert again.returncode == 0 and again.stdout.strip() == "d@v1", again.stderr
    assert versions_of(store, env) == ["d@v1"]
    shown = cli("datasets", "card", "d@v1", "--store", store, env=env)
    assert shown.returncode == 0, shown.stderr


# --- 6. gc across hosts, pid namespaces and clocks ---------------------------------------------------

def start_in_namespace(prefix: list[str], *args, stop_at: str, cwd: Path | None = None
                       ) -> tuple[subprocess.Popen, int]:
    """``PREFIX python cli.py ARGS`` stopped at ``stop_at``; the Popen and the stopped python's host pid."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAFELANE_")}
    env["SAFELANE_STOP_AT"] = stop_at
    proc = subprocess.Popen([*prefix, sys.executable, str(ROOT / "cli.py"), *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} before {stop_at}: {proc.stderr.read()}")
        for pid in _descendants(proc.pid):
            try:
                state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if state == "T":
                return proc, pid
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"never reached {stop_at}")


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            todo += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except OSError:
            pass
    return out


def age(paths, seconds: float) -> None:
    then = time.time() - seconds
    for p in paths:
        os.utime(p, (then, then))


def gc_beside_a_stopped_publisher(tmp_path, prefix: list[str], gc_prefix: tuple = (), older_than="20s",
                                  intent_age_s: float = 30.0, files_age_s: float = 7200.0):
    """A collect stopped before its manifest (in ``prefix``'s namespace), gc run beside it, then let go.

    Returns (the collect's result, gc's JSON, whether the version validates).
    """
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not installed")
    store = tmp_path / "store"
    proc, pid = start_in_namespace(prefix, *COLLECT, "--store", store, stop_at="store:before-manifest")
    try:
        intents = list((store / "d" / "publishing").glob("*.json"))
        assert intents
        age([p for p in (store / "d").rglob("*") if p.is_file() and p not in intents], files_age_s)
        age(intents, intent_age_s)       # last renewed that long ago (the stopped writer renews nothing)
        gc = subprocess.run([*(gc_prefix or (sys.executable,)), str(ROOT / "cli.py"), "datasets", "gc",
                             "--older-than", older_than, "--store", str(store), "--json"],
                            capture_output=True, text=True, timeout=300)
        assert gc.returncode == 0, gc.stderr
    finally:
        os.kill(pid, signal.SIGCONT)
    out, err = proc.communicate(timeout=300)
    valid = proc.returncode == 0 and cli("datasets", "validate", "d@v1", "--store", store).returncode == 0
    return proc.returncode, json.loads(gc.stdout), valid, err


def test_gc_keeps_the_files_of_a_publisher_on_another_host(tmp_path):
    code, gc, valid, err = gc_beside_a_stopped_publisher(
        tmp_path, ["unshare", "--uts", "sh", "-c", 'hostname otherhost && exec "$@"', "sh"])
    assert gc["removed"] == [], gc
    assert code == 0 and valid, err


def test_gc_keeps_the_files_of_a_publisher_in_another_pid_namespace(tmp_path):
    # same hostname; the publisher's process id (4,000,000 in its namespace) names no process here
    prefix = ["unshare", "--pid", "--fork", "--mount-proc", "sh", "-c",
              'echo 3999999 > /proc/sys/kernel/ns_last_pid && "$@"', "sh"]
    code, gc, valid, err = gc_beside_a_stopped_publisher(tmp_path, prefix)
    assert gc["removed"] == [], gc
    assert code == 0 and valid, err


CLOCK_AHEAD = ("-c", "import runpy, sys, time; real = time.time; time.time = lambda: real() + 7200; "
               "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')")


def test_gc_with_a_clock_two_hours_ahead_keeps_a_live_publish(tmp_path):
    code, gc, valid, err = gc_beside_a_stopped_publisher(
        tmp_path, ["unshare", "--uts", "sh", "-c", 'hostname otherhost && exec "$@"', "sh"],
        gc_prefix=(sys.executable, *CLOCK_AHEAD), older_than="1h", intent_age_s=0.0, files_age_s=0.0)
    assert gc["removed"] == [], gc
    assert code == 0 and valid, err


def test_the_host_tag_tells_pid_namespaces_apart():
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not installed")
    code = "from safelane.datasets.intents import HOST_TAG; print(HOST_TAG)"
    here = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    there = subprocess.run(["unshare", "--pid", "--fork", sys.executable, "-c", code], capture_output=True,
                           text=True, check=True).stdout
    assert here.strip() and there.strip() and here != there


# --- 7. push of an edited manifest ----------------------------------------------------------------

def test_push_refuses_a_manifest_edited_within_its_schema(tmp_path):
    src, dst = tmp_path / "a", tmp_path / "b"
    assert cli(*COLLECT, "--store", src).returncode == 0
    manifest = src / "d" / "manifests" / "v1.json"
    data = json.loads(manifest.read_text())
    data["rows"] = 999999
    manifest.write_text(json.dumps(data, indent=1, sort_keys=True))
    line = assert_one_line_error(cli("datasets", "push", "d@v1", "--to", dst, "--store", src))
    assert "does not validate" in line
    assert not (dst / "d" / "manifests").exists() or not list((dst / "d" / "manifests").iterdir())


# --- 11. a trickling server ---------------------------------------------------------------------------

def test_a_trickling_server_ends_a_command_within_its_deadline(proxy):
    p, env, store = proxy
    assert cli(*COLLECT, "--store", store, env=env).returncode == 0
    p.add(Rule("trickle", method="GET", bytes_per_s=40.0))
    started = time.monotonic()
    r = cli("datasets", "show", "d@v1", "--store", store, env=env, timeout=200)
    assert "no complete reply within" in assert_one_line_error(r)
    assert time.monotonic() - started < 150        # 330 s at a9328fa; the bound is DEADLINE_S per call


# --- 10. a streamed fit whose data files are lost on the network ----------------------------------

def test_a_streamed_fit_names_a_network_failure_as_one(proxy, tmp_path):
    p, env, store = proxy
    many = ("collect", "--policy", "rule", "--episodes", "60", "--num-envs", "30", "--dataset", "d",
            "--no-progress", "--store", store)
    assert cli(*many, env=env).returncode == 0
    p.add(Rule("lose", method="GET", path_part="/d/files/"))   # data files only: the index is read
    r = cli("fit-rnn", "--dataset", "d@v1", "--store", store, "--run-dir", tmp_path / "fit",
            "--memory-mb", "4", *FIT, env=env, timeout=400)
    line = assert_one_line_error(r)
    assert "not a readable Parquet file" not in line and "cannot read" in line
