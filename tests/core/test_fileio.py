"""Crash-safe writes, stale temporaries, directory checks, strict JSON records and crash points."""

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from safelane.core.errors import ConfigError, SafelaneError
from safelane.core.fileio import check_directory, check_file_target, replace_atomically, write_text_atomic
from safelane.core.records import MAX_JSON_BYTES, parse_record, read_json_file


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_dead_writers_temporary_directory_and_its_contents_are_removed(tmp_path):
    stale = tmp_path / f".model.bin.{dead_pid()}-ab12.tmp"
    stale.mkdir()
    (stale / "model.bin.tmpXYZ").write_bytes(b"\0" * 1000)  # a writer's own temporary inside
    old_style = tmp_path / ".model.bin.k3j4.tmp"
    old_style.write_bytes(b"left by an older safelane")
    live = tmp_path / f".model.bin.{os.getpid()}-cd34.tmp"
    live.mkdir()  # a writer still running keeps its directory
    write_text_atomic(tmp_path / "model.bin", "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["model.bin", live.name])


def test_an_interrupted_write_keeps_the_old_file_and_leaves_nothing(tmp_path):
    write_text_atomic(tmp_path / "a.json", "old")

    def interrupted(tmp):
        Path(tmp).write_text("half")
        Path(tmp + ".tmpXYZ").write_text("the writer's own temporary")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        replace_atomically(tmp_path / "a.json", interrupted)
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
    assert (tmp_path / "a.json").read_text() == "old"


def test_directory_checks_refuse_files_before_creating_anything(tmp_path):
    (tmp_path / "f").write_text("x")
    for target in (tmp_path / "f", tmp_path / "f" / "sub" / "deeper"):
        with pytest.raises(ConfigError, match="not a directory"):
            check_directory(target, "--run-dir")
    assert check_directory(tmp_path / "new" / "dir", "--run-dir") == tmp_path / "new" / "dir"
    assert not (tmp_path / "new").exists()
    with pytest.raises(ConfigError, match="is a directory"):
        check_file_target(tmp_path, "--out")
    with pytest.raises(ConfigError, match="does not exist"):
        check_file_target(tmp_path / "missing" / "x.mcap", "--out")


@dataclass(frozen=True)
class Inner:
    rate: float = 1.0

    def __post_init__(self):
        if self.rate < 0:
            raise ConfigError(f"rate must be >= 0, got {self.rate}")


@dataclass(frozen=True)
class Outer:
    name: str
    count: int
    inner: Inner = Inner()
    sizes: tuple[int, ...] = (1, 2)


@pytest.mark.parametrize("data, message", [
    ({"name": "a", "count": "3"}, "count: Input should be a valid integer"),
    ({"name": "a", "count": True}, "count"),
    ({"name": "a"}, "count: Field required"),
    ({"name": "a", "count": 1, "bogus": 2}, "unknown field 'bogus'"),
    ({"name": "a", "count": 1, "inner": {"rate": 1, "x": 0}}, "unknown field 'inner.x'"),
    ({"name": "a", "count": 1, "inner": {"rate": -1}}, "rate must be >= 0"),
    ([1, 2], "Input should be"),
])
def test_records_are_validated_strictly_with_one_line(data, message):
    with pytest.raises(SafelaneError, match=message) as info:
        parse_record(Outer, data, "thing.json")
    assert "\n" not in str(info.value) and str(info.value).startswith("thing.json")


def test_a_valid_record_round_trips_with_tuples():
    assert parse_record(Outer, {"name": "a", "count": 2, "sizes": [3]}, "x") == Outer("a", 2, sizes=(3,))


@pytest.mark.parametrize("content, message", [(b"\xff\xfe\x00", "not valid JSON"), (b"{", "not valid JSON"),
                                              (b"[" * 100_000, "not valid JSON")])
def test_unreadable_json_files_are_one_line(tmp_path, content, message):
    (tmp_path / "f.json").write_bytes(content)
    with pytest.raises(SafelaneError, match=message):
        read_json_file(tmp_path / "f.json")


def test_huge_and_directory_json_files_are_refused_unread(tmp_path):
    with open(tmp_path / "big.json", "wb") as fh:
        fh.truncate(MAX_JSON_BYTES + 1)
    with pytest.raises(SafelaneError, match="larger than"):
        read_json_file(tmp_path / "big.json")
    with pytest.raises(SafelaneError, match="is a directory"):
        read_json_file(tmp_path)


def test_a_crash_point_kills_on_the_chosen_pass_only():
    code = ("from safelane.core.failpoints import crash_point\n"
            "for i in range(5):\n    print(i, flush=True)\n    crash_point('loop')\n")
    env = {**os.environ, "SAFELANE_CRASH_AT": "loop:3"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == -9 and r.stdout.split() == ["0", "1", "2"]
    env["SAFELANE_CRASH_AT"] = "other"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and r.stdout.split() == ["0", "1", "2", "3", "4"]
