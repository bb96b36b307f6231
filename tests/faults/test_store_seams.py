"""The store's seams in real processes: gc beside publishes, files reused by name, full disks, links.

Each case is a class of failure that once lost or corrupted data with exit status 0 (issue 25):
``datasets gc`` deleting what a derived version or a copy in progress needed, a corrupt file trusted
because its name was right, a full disk after the commit point turned into a failure, a manifest or
data file that is a symbolic link. A publisher is stopped at an exact place with
``SAFELANE_STOP_AT`` (SIGSTOP), the world is changed under it, and it is let go with SIGCONT.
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

from ..conftest import default_sigint
from .conftest import ROOT, assert_one_line_error, built_once, cli

pytestmark = pytest.mark.slow

TWO_HOURS_S = 7200


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A store with ``d@v1`` (three data files) and ``e@v1`` (one), made once for the module."""
    return built_once(tmp_path_factory, "seams-source", make_source) / "store"


def make_source(base: Path) -> None:
    store = base / "store"
    for name, episodes, seed in (("d", 12, 0), ("e", 4, 500)):
        r = cli("collect", "--policy", "rule", "--episodes", episodes, "--num-envs", "4",
                "--episodes-per-shard", "4", "--dataset", name, "--seed", seed, "--store", store,
                "--no-progress")
        assert r.returncode == 0, r.stderr


@pytest.fixture
def store(source, tmp_path) -> Path:
    """A private copy of the module's store whose every file is two hours old."""
    copy = tmp_path / "store"
    shutil.copytree(source, copy)
    age(copy)
    return copy


def age(root: Path, seconds: float = TWO_HOURS_S) -> None:
    """Make every file below ``root`` ``seconds`` old."""
    old = time.time() - seconds
    for path in root.rglob("*"):
        if path.is_file():
            os.utime(path, (old, old))


def start_stopped(*args, stop_at: str, cwd: Path | None = None) -> subprocess.Popen:
    """``python cli.py ARGS``, stopped (SIGSTOP) the first time it passes ``stop_at``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAFELANE_")}
    env["SAFELANE_STOP_AT"] = stop_at
    proc = subprocess.Popen([sys.executable, str(ROOT / "cli.py"), *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=cwd, preexec_fn=default_sigint)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} before {stop_at}: {proc.stderr.read()}")
        state = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        if state == "T":
            return proc
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"never reached {stop_at}")


def resume(proc: subprocess.Popen) -> subprocess.CompletedProcess:
    """Let a stopped process go on and wait for it."""
    os.kill(proc.pid, signal.SIGCONT)
    stdout, stderr = proc.communicate(timeout=600)
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def validate_all(store: Path) -> None:
    """Every version of every dataset in ``store`` validates."""
    from safelane.datasets.store import DatasetStore
    from safelane.datasets.validate import validate

    s = DatasetStore(store)
    for name in s.names():
        for v in s.versions(name):
            assert validate(s, f"{name}@v{v}") == [], f"{name}@v{v}"


def gc(store: Path, grace: str = "30m") -> dict:
    r = cli("datasets", "gc", "--older-than", grace, "--store", store, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


# --- 1. gc beside derived versions and copies ----------------------------------------------------------

DERIVED = {  # operation -> (its arguments, where to stop it, the versions it publishes)
    "filter-as": (("datasets", "filter", "d@v1", "--where", "length > 0", "--as", "f"), "store:file-shared",
                  ["f@v1"]),
    "filter-default": (("datasets", "filter", "d@v1", "--where", "length > 0"), "store:file-shared",
                       ["d-filtered@v1"]),
    "filter-cut": (("datasets", "filter", "d@v1", "--where", "episode_id > 0", "--as", "f"),
                   "store:file-written", ["f@v1"]),
    "split": (("datasets", "split", "d@v1", "--fractions", "0.5,0.5", "--seed", "3"), "store:before-manifest",
              ["d-train@v1", "d-test@v1"]),
    "merge": (("datasets", "merge", "d@v1", "e@v1", "--as", "m"), "store:before-manifest", ["m@v1"]),
    "compact": (("datasets", "compact", "d@v1", "--target-mb", "100", "--as", "c"), "store:file-written",
                ["c@v1"]),
    "before-manifest": (("datasets", "filter", "d@v1", "--where", "length > 0", "--as", "f"),
                        "store:before-manifest", ["f@v1"]),
}


@pytest.mark.parametrize("operation", list(DERIVED))
def test_gc_beside_a_stopped_derived_publish_deletes_nothing_it_needs(store, operation):
    args, stop_at, published = DERIVED[operation]
    proc = start_stopped(*args, "--store", store, stop_at=stop_at)
    try:
        out = gc(store)
        assert out["publishing"], out                      # the stopped publisher's intent was seen
        assert out["removed"] == [] and out["kept_for_publish"] > 0, out
    finally:
        done = resume(proc)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == published
    validate_all(store)
    after = gc(store, "0s")                                 # the publish is over: nothing of it is garbage
    assert after["publishing"] == [] and after["removed"] == []
    validate_all(store)


def test_gc_after_a_killed_publish_collects_its_files(store):
    r = cli("datasets", "filter", "d@v1", "--where", "episode_id > 0", "--as", "f", "--store", store,
            crash="store:before-manifest")
    assert r.returncode == -signal.SIGKILL
    assert list((store / "f" / "publishing").iterdir())      # its intent is left behind, stale
    written = [p for sub in ("files", "index") for p in (store / "f" / sub).iterdir()]
    assert len(written) == 6                                  # the cut file, two links, and their indexes
    out = gc(store, "0s")
    assert out["publishing"] == [] and sorted(out["removed"]) == sorted(map(str, written))
    assert not list((store / "f" / "publishing").iterdir())
    validate_all(store)


def test_gc_beside_a_stopped_copy_deletes_nothing_it_needs(store, tmp_path):
    dst = tmp_path / "dst"
    assert cli("datasets", "push", "e@v1", "--to", dst, "--store", store).returncode == 0
    age(dst)
    proc = start_stopped("datasets", "push", "d@v1", "--to", dst, "--store", store,
                         stop_at="store:copied-file")
    try:
        assert gc(dst)["publishing"]
    finally:
        done = resume(proc)
    assert done.returncode == 0, done.stderr
    validate_all(dst)


def test_a_gc_killed_with_files_set_aside_has_them_put_back(store):
    from safelane.datasets.intents import ASIDE_DIR, aside_name

    manifest = json.loads((store / "d" / "manifests" / "v1.json").read_text())
    wanted = manifest["files"][0]["path"]
    aside = store / "d" / ASIDE_DIR
    aside.mkdir()
    name = aside_name("files", Path(wanted).name).replace(f"{os.getpid()}-", "999999999-", 1)
    (store / "d" / wanted).rename(aside / name)             # what a gc SIGKILLed mid-way leaves
    out = gc(store)
    assert out["put_back"] == 1 and (store / "d" / wanted).is_file()
    validate_all(store)


# --- 2. a file with the right name and the wrong bytes ------------------------------------------------

def flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["data-flip", "data-truncate", "index-flip"])
@pytest.mark.parametrize("direction", ["push", "pull"])
def test_a_copy_repairs_a_corrupt_file_at_the_destination(store, tmp_path, damage, direction):
    dst = tmp_path / "dst"
    args = ("push", "d@v1", "--to", dst, "--store", store) if direction == "push" else \
        ("pull", "d@v1", "--from", store, "--store", dst)
    assert cli("datasets", *args).returncode == 0
    manifest = json.loads((dst / "d" / "manifests" / "v1.json").read_text())
    entry = manifest["files"][1]
    index = f"index/{entry['index_sha256']}.parquet"
    victim = dst / "d" / (entry["path"] if damage.startswith("data") else index)
    if damage == "data-truncate":
        victim.write_bytes(victim.read_bytes()[:100])
    else:
        flip_a_byte(victim)
    assert cli("datasets", "validate", "d@v1", "--store", dst).returncode != 0
    (dst / "d" / "manifests" / "v1.json").unlink()          # as if an earlier copy had been interrupted
    r = cli("datasets", *args)
    assert r.returncode == 0, r.stderr
    validate_all(dst)
    flip_a_byte(victim)                                     # the version is there: copied again, repaired
    r = cli("datasets", *args)
    assert r.returncode == 0, r.stderr
    validate_all(dst)


def test_a_derived_version_replaces_a_corrupt_file_under_its_name(store):
    manifest = json.loads((store / "d" / "manifests" / "v1.json").read_text())
    target = store / "f" / manifest["files"][0]["path"]
    target.parent.mkdir(parents=True)
    target.write_bytes(b"not the file")                    # a stray file of the right name
    r = cli("datasets", "filter", "d@v1", "--where", "length > 0", "--as", "f", "--store", store)
    assert r.returncode == 0, r.stderr
    validate_all(store)


# --- 3. a full disk, before and after the commit point ------------------------------------------------

@pytest.fixture
def small_disk(tmp_path):
    """A 64 MiB tmpfs mounted for the test (needs root, as CI is), unmounted after."""
    where = tmp_path / "disk"
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(where)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(disk: Path) -> None:
    """Write a filler file until the disk is full (a MiB at a time, then 512 bytes)."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        for size in (1 << 20, 512):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError:
                pass
    finally:
        os.close(fd)


def temporaries(root: Path) -> list[Path]:
    """Temporaries left below ``root``: files in a ``tmp`` directory and ``*.tmp`` entries."""
    return [p for p in root.rglob("*") if (p.parent.name == "tmp" and p.is_file()) or p.name.endswith(".tmp")]


COLLECT = ("collect", "--policy", "rule", "--episodes", "4", "--num-envs", "4", "--dataset", "d",
           "--no-progress")


def test_a_full_disk_after_the_commit_is_a_warning_not_a_failure(small_disk):
    store = small_disk / "store"
    proc = start_stopped(*COLLECT, "--store", store, stop_at="store:after-manifest")
    fill(small_disk)
    done = resume(proc)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "d@v1" and "Traceback" not in done.stderr
    assert "is published but its dataset card was not written" in done.stderr
    assert temporaries(store) == []
    (small_disk / "filler").unlink()
    validate_all(store)
    assert cli("datasets", "list", "--store", store).stdout.count("d@v") == 1


@pytest.mark.parametrize("stop_at", ["collect:recorded", "store:before-manifest"])
def test_a_full_disk_before_the_commit_fails_in_one_line_and_leaves_nothing(small_disk, stop_at):
    store = small_disk / "store"
    proc = start_stopped(*COLLECT, "--store", store, stop_at=stop_at)
    fill(small_disk)
    done = resume(proc)
    line = assert_one_line_error(done, code=done.returncode)
    assert done.returncode != 0 and str(small_disk) in line and "No space left" in line
    assert temporaries(store) == []
    assert not (store / "d" / "manifests").exists() or not list((store / "d" / "manifests").iterdir())
    (small_disk / "filler").unlink()
    r = cli(*COLLECT, "--store", store)
    assert r.returncode == 0 and r.stdout.strip() == "d@v1"
    validate_all(store)


def test_a_full_disk_under_fit_rnn_fails_in_one_line_and_leaves_no_artifact(small_disk, source):
    proc = start_stopped("fit-rnn", "--dataset", "d@v1", "--store", source, "--history", "4",
                         "--horizon", "2", "--max-epochs", "1", "--hidden", "8", "--no-progress",
                         "--run-dir", small_disk / "fit", stop_at="fit:trained")
    fill(small_disk)
    done = resume(proc)
    assert_one_line_error(done, code=done.returncode)
    assert done.returncode != 0
    assert temporaries(small_disk / "fit") == []
    assert not (small_disk / "fit" / "predictor.safetensors").exists()


# --- 7. links ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("link", ["dangling", "looping", "to-a-valid-copy"])
def test_a_manifest_that_is_a_symlink_is_reported_and_blocks_publishing_in_one_line(store, tmp_path, link):
    manifests = store / "d" / "manifests"
    v2 = manifests / "v2.json"
    if link == "dangling":
        v2.symlink_to(tmp_path / "nowhere.json")
    elif link == "looping":
        v2.symlink_to(v2)
    else:
        shutil.copy(manifests / "v1.json", tmp_path / "v2.json")
        v2.symlink_to(tmp_path / "v2.json")
    listed = cli("datasets", "list", "--store", store)
    assert listed.returncode == 1 and "d@v2" in listed.stderr and "symbolic link" in listed.stderr
    assert "d@v1" in listed.stdout
    r = cli("datasets", "validate", "d", "--store", store)
    assert r.returncode != 0 and "symbolic link" in (r.stdout + r.stderr)
    assert "symbolic link" in assert_one_line_error(cli("datasets", "show", "d@v2", "--store", store))
    before = sorted((store / "d" / "files").iterdir())
    started = time.monotonic()
    line = assert_one_line_error(cli(*COLLECT, "--store", store))     # says what blocks it, at once
    assert "v2.json is a symbolic link" in line and time.monotonic() - started < 120
    assert sorted((store / "d" / "files").iterdir()) == before and temporaries(store) == []
    v2.unlink()
    r = cli(*COLLECT, "--store", store)
    assert r.returncode == 0 and r.stdout.strip() == "d@v2", r.stderr


@pytest.mark.parametrize("what", ["data-file", "index-file", "files-directory"])
def test_a_store_file_linked_outside_the_store_is_refused(store, tmp_path, what):
    manifest = json.loads((store / "d" / "manifests" / "v1.json").read_text())
    entry = manifest["files"][0]
    outside = tmp_path / "outside"
    outside.mkdir()
    if what == "files-directory":
        victim = store / "d" / "files"
        shutil.move(victim, outside / "files")
        victim.symlink_to(outside / "files")
    else:
        index = f"index/{entry['index_sha256']}.parquet"
        victim = store / "d" / (entry["path"] if what == "data-file" else index)
        shutil.move(victim, outside / victim.name)
        victim.symlink_to(outside / victim.name)
    r = cli("datasets", "validate", "d@v1", "--store", store)
    assert r.returncode == 1 and ("symbolic link" in r.stdout or "outside the store" in r.stdout), r.stdout
    reader = ("datasets", "episodes", "d@v1") if what == "index-file" else \
        ("fit-rnn", "--dataset", "d@v1", "--history", "4", "--horizon", "2", "--max-epochs", "1",
         "--hidden", "8", "--no-progress", "--run-dir", tmp_path / "fit")
    line = assert_one_line_error(cli(*reader, "--store", store))
    assert "symbolic link" in line or "outside the store" in line


def test_a_missing_episode_index_is_named_as_one(store):
    manifest = json.loads((store / "d" / "manifests" / "v1.json").read_text())
    (store / "d" / "index" / f"{manifest['files'][0]['index_sha256']}.parquet").unlink()
    line = assert_one_line_error(cli("datasets", "episodes", "d@v1", "--store", store))
    assert "episode index" in line and "is missing" in line and "data file" not in line
