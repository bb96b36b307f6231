"""Inputs that are consistent but wrong, inputs that explode, and the messages they get.

An artifact whose sidecar matches but whose tensors are nonsense, a config file that holds what the
command line refuses, a YAML or MCAP bomb, a ``--where`` number in another script, a report on
episodes the predictor trained on: each is refused (one line, exit 2, before any inference or
allocation) or said in the output, in a real subprocess.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ROOT, assert_one_line_error, built_once, cli

pytestmark = pytest.mark.slow

FIT = ("--history", "4", "--horizon", "2", "--max-epochs", "1", "--hidden", "8", "--no-progress")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A store with ``d@v1``, a predictor fitted on it, and an MCAP of two episodes."""
    return built_once(tmp_path_factory, "content-world", make_world)


def make_world(w: Path) -> None:
    for args in (("collect", "--policy", "rule", "--episodes", "16", "--num-envs", "4", "--dataset", "d",
                  "--store", w / "store", "--no-progress"),
                 ("fit-rnn", "--dataset", "d@v1", "--store", w / "store", "--run-dir", w / "fit", *FIT),
                 ("datasets", "export-mcap", "d@v1", "--episodes", "0,1", "--out", w / "drive.mcap",
                  "--store", w / "store")):
        r = cli(*args)
        assert r.returncode == 0, (args, r.stderr)


# --- 4. artifacts consistent with their sidecar, wrong in content ------------------------------------

def rewrite_artifact(src: Path, dst: Path, change) -> Path:
    """A copy of the artifact with ``change(tensors)`` applied and its sidecar made to match."""
    from safetensors import safe_open
    from safetensors.torch import save

    with safe_open(str(src), framework="pt") as fh:
        meta, tensors = fh.metadata(), {k: fh.get_tensor(k) for k in fh.keys()}
    change(tensors)
    data = save(tensors, metadata=meta)
    dst.write_bytes(data)
    Path(f"{dst}.sha256").write_text(f"{hashlib.sha256(data).hexdigest()}  {dst.name}\n")
    return dst


def _set(name, value):
    def change(t):
        t[name] = value(t[name])
    return change


def _drop(name):
    def change(t):
        del t[name]
    return change


def _add(name):
    def change(t):
        import torch
        t[name] = torch.zeros(3)
    return change


ARTIFACT_DAMAGE = {
    "zero-state-std": (_set("state_std", lambda v: v * 0), "normalization scale 'state_std'"),
    "negative-delta-std": (_set("delta_std", lambda v: -v), "normalization scale 'delta_std'"),
    "int64-weights": (_set("head.weight", lambda v: (v * 0 + 1e18).long()), "'head.weight' is int64"),
    "float64-weights": (_set("head.bias", lambda v: v.double()), "'head.bias' is float64"),
    "float64-mean": (_set("state_mean", lambda v: v.double()), "'state_mean' is float64"),
    "permuted-feature-index": (_set("dx_index", lambda v: v.flip(0)), "'dx_index' differs"),
    "huge-index-buffer": (_set("dv_index", lambda v: v * 0 + 10**12), "'dv_index' differs"),
    "wrong-horizon-times": (_set("step_s", lambda v: v * 2), "'step_s' differs"),
    "wrong-shape": (_set("head.bias", lambda v: v[:-1]), "'head.bias' is float32"),
    "missing-tensor": (_drop("head.bias"), "lacks tensor 'head.bias'"),
    "extra-tensor": (_add("backdoor"), "has a tensor 'backdoor'"),
}


@pytest.mark.parametrize("damage", list(ARTIFACT_DAMAGE))
def test_an_artifact_with_nonsense_tensors_is_refused_before_inference(world, tmp_path, damage):
    change, expected = ARTIFACT_DAMAGE[damage]
    src = world / "fit" / "predictor.safetensors"
    bad = rewrite_artifact(src, tmp_path / "predictor.safetensors", change)
    for args in (("predictor-report", "--predictor", bad, "--dataset", "d@v1", "--store", world / "store",
                  "--out", tmp_path / "rep"),
                 ("train-agent", "--safety", "both", "--predictor", bad, "--episodes", "2", "--run-dir",
                  tmp_path / "both", "--no-progress")):
        line = assert_one_line_error(cli(*args))
        assert expected in line, line
        assert not (tmp_path / "rep").exists() and not (tmp_path / "both").exists()


# --- 5. inputs that explode ----------------------------------------------------------------------------

_MEASURE = (
    "import os, subprocess, sys, threading\n"
    "proc = subprocess.Popen(sys.argv[3:])\n"
    "threading.Timer(float(sys.argv[2]), proc.kill).start()\n"
    "_, status, usage = os.wait4(proc.pid, 0)\n"
    "open(sys.argv[1], 'w').write(str(usage.ru_maxrss))\n"
    "os._exit(os.waitstatus_to_exitcode(status))\n"
)
"""Run a command from a small fresh process and record its peak resident memory (KiB).

``wait4`` straight from pytest would not do: Linux carries the high-water mark of the forking (here
vfork-sharing) process into the child's ``ru_maxrss``, so a pytest that had grown to 800 MB made every
child look 800 MB large. A fresh interpreter of ~10 MB keeps that inherited floor negligible."""


def run_measured(*args, timeout: float = 300) -> tuple[subprocess.CompletedProcess, float]:
    """``python cli.py ARGS`` and the peak resident memory of that very process, MB."""
    import os
    import tempfile

    env = {k: v for k, v in os.environ.items() if not k.startswith("SAFELANE_")}
    with tempfile.TemporaryDirectory() as tmp:
        peak_file = os.path.join(tmp, "peak")
        measure = [sys.executable, "-c", _MEASURE, peak_file, str(timeout)]
        command = [*measure, sys.executable, str(ROOT / "cli.py")]
        r = subprocess.run([*command, *map(str, args)], capture_output=True, text=True, env=env,
                           timeout=timeout + 30)
        with open(peak_file) as f:
            return r, int(f.read()) / 1024


def _level(i: int) -> str:
    return f"&{chr(97 + i)} [" + ",".join([f"*{chr(96 + i)}"] * 10 if i else ["5"] * 10) + "]"


BOMB = "".join(f"{chr(97 + i)}: {_level(i)}\n" for i in range(9))
"""Nine levels of ten aliases each: 10^9 values from 330 bytes, at the top level."""
BOMB_IN_LIST = "traffic:\n" + "".join(f"  - {_level(i)}\n" for i in range(9))
"""The same inside a list option the command knows (the code before the fix grew past 1.2 GB in 30 s)."""


@pytest.mark.parametrize("where", ["top", "list-option"])
def test_a_yaml_alias_bomb_is_refused_in_bounded_memory_and_time(tmp_path, where):
    text = BOMB if where == "top" else BOMB_IN_LIST
    (tmp_path / "bomb.yaml").write_text(text)
    assert len(text) < 500
    r, peak = run_measured("evaluate", "--policy", "rule", "--config", tmp_path / "bomb.yaml", "--out",
                           tmp_path / "e", timeout=60)
    assert "expands to more than" in assert_one_line_error(r)
    assert peak < 400 and not (tmp_path / "e").exists()


def mcap_with_chunk(src: Path, dst: Path, **changes) -> Path:
    """A copy of an MCAP file whose first chunk has ``changes`` (compression, data, size claims)."""
    import dataclasses

    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    builder, done = RecordBuilder(), False
    with open(src, "rb") as fh:
        for record in StreamReader(fh, emit_chunks=True).records:
            if isinstance(record, Chunk) and not done:
                record, done = dataclasses.replace(record, **changes), True
            record.write(builder)
    dst.write_bytes(b"\x89MCAP0\r\n" + bytes(builder.end()) + b"\x89MCAP0\r\n")
    return dst


def lz4_frame(data: bytes) -> bytes:
    import lz4.frame

    return lz4.frame.compress(data)


def zstd_bomb(size: int) -> bytes:
    """``size`` zero bytes, zstd-compressed as one frame (a few KB per GiB)."""
    import zstandard

    compressor = zstandard.ZstdCompressor(level=19).compressobj(size=size)
    block = b"\0" * (1 << 20)
    out = [compressor.compress(block) for _ in range(size >> 20)]
    return b"".join(out) + compressor.flush()


MCAP_DAMAGE = {
    "zstd-bomb-claimed": (lambda: {"data": zstd_bomb(1 << 30), "uncompressed_size": 1 << 30},
                          "claims 1,073,741,824 bytes uncompressed"),
    "zstd-bomb-hidden": (lambda: {"data": zstd_bomb(1 << 30)}, "decompresses to more than"),
    "unknown-compression": (lambda: {"compression": "brotli"}, "uses compression 'brotli'"),
    "absurd-claimed-size": (lambda: {"uncompressed_size": 1 << 60}, "bytes uncompressed, more than"),
    "lz4-claims-less": (lambda: {"compression": "lz4", "data": lz4_frame(b"\0" * 5000),
                                 "uncompressed_size": 10}, "decompresses to more than"),
}


@pytest.mark.parametrize("damage", list(MCAP_DAMAGE))
def test_a_crafted_mcap_chunk_is_refused_in_bounded_memory(world, tmp_path, damage):
    changes, expected = MCAP_DAMAGE[damage]
    bad = mcap_with_chunk(world / "drive.mcap", tmp_path / "bad.mcap", **changes())
    assert bad.stat().st_size < 2 << 20
    r, peak = run_measured("datasets", "import-mcap", bad, "--dataset", "imp", "--store", tmp_path / "s")
    line = assert_one_line_error(r)
    assert expected in line and "ends early" not in line, line
    assert peak < 600, peak
    assert not (tmp_path / "s").exists() or not list((tmp_path / "s").rglob("*.json"))


@pytest.mark.parametrize("which", ["data-file", "episode-index"])
def test_a_parquet_file_claiming_a_huge_expansion_is_refused_before_decoding(world, tmp_path, which):
    """A zstd column of 20 M zeros: a few KB on disk, 160 MB claimed; the manifest made to match."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    store = tmp_path / "store"
    shutil.copytree(world / "store", store)
    manifest_path = store / "d" / "manifests" / "v1.json"
    manifest = json.loads(manifest_path.read_text())
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table({"episode_id": np.zeros(20_000_000, np.int64)}), sink, compression="zstd")
    bomb = sink.getvalue().to_pybytes()
    digest = hashlib.sha256(bomb).hexdigest()
    entry = manifest["files"][0]
    if which == "data-file":
        (store / "d" / entry["path"]).unlink()
        entry.update(path=f"files/{digest}.parquet", sha256=digest, bytes=len(bomb))
        (store / "d" / entry["path"]).write_bytes(bomb)
        reader = ("fit-rnn", "--dataset", "d@v1", "--run-dir", tmp_path / "fit", *FIT)
    else:
        entry["index_sha256"] = digest
        (store / "d" / "index" / f"{digest}.parquet").write_bytes(bomb)
        reader = ("datasets", "episodes", "d@v1")
    manifest_path.write_text(json.dumps(manifest))
    assert len(bomb) < 1 << 20
    r, peak = run_measured(*reader, "--store", store)
    line = assert_one_line_error(r)
    assert "claim" in line and "uncompressed" in line, line
    assert peak < 600, peak
    r = cli("datasets", "validate", "d@v1", "--store", store)
    assert r.returncode == 1 and "uncompressed" in r.stdout


def test_the_exporters_mcap_still_imports(world, tmp_path):
    r = cli("datasets", "import-mcap", world / "drive.mcap", "--dataset", "imp", "--store", tmp_path / "s")
    assert r.returncode == 0, r.stderr


# --- 6. config files and the command line: one validation path ----------------------------------------

CONFIG_CASES = {
    "int-beyond-64-bits": ("episodes: 123456789012345678901234567890\n", "episodes: must fit in 64 bits"),
    "nested-int-beyond-64-bits": ("ddqn:\n  batch_size: 99999999999999999999\n", "ddqn.batch_size: must fit"),
    "duplicate-yaml-key": ("episodes: 2\nepisodes: 3\n", "key 'episodes' appears twice"),
    "duplicate-json-key": ('{"episodes": 2, "seed": 1, "episodes": 3}', "key 'episodes' appears twice"),
    "nested-duplicate": ("ddqn:\n  lr: 0.001\n  lr: 0.01\n", "key 'lr' appears twice"),
    "infinite-number": ("ddqn:\n  lr: .inf\n", "ddqn.lr: must be a finite number"),
    "nan-number": ("dynamic_penalty: .nan\n", "dynamic_penalty: must be a finite number"),
}


@pytest.mark.parametrize("case", list(CONFIG_CASES))
def test_a_config_file_is_held_to_the_command_lines_checks(tmp_path, case):
    text, expected = CONFIG_CASES[case]
    (tmp_path / "c.yaml").write_text(text)
    line = assert_one_line_error(cli("train-agent", "--config", tmp_path / "c.yaml", "--run-dir",
                                     tmp_path / "r", "--no-progress", timeout=60))
    assert expected in line, line
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("edit", ["duplicate-key", "int-beyond-64-bits"])
def test_a_run_config_json_is_held_to_the_same_checks(tmp_path, edit):
    run = tmp_path / "run"
    r = cli("train-agent", "--safety", "handcrafted", "--episodes", "2", "--eval-every", "2",
            "--eval-episodes", "2", "--run-dir", run, "--no-progress")
    assert r.returncode == 0, r.stderr
    text = (run / "config.json").read_text()
    if edit == "duplicate-key":
        text = text.replace('{', '{"episodes": 2, ', 1)
    else:
        text = text.replace('"episodes": 2', '"episodes": 123456789012345678901234567890', 1)
    (run / "config.json").write_text(text)
    line = assert_one_line_error(cli("evaluate", "--agent", run, "--episodes", "5", "--out", tmp_path / "e",
                                     "--no-progress"))
    assert ("duplicate key 'episodes'" if edit == "duplicate-key" else "must fit in 64 bits") in line


# --- 11. a report on episodes the predictor trained on -------------------------------------------------

@pytest.mark.parametrize("derive", ["filter", "split-train", "merge", "compact", "same"])
def test_a_report_leaves_out_the_episodes_the_predictor_saw(world, tmp_path, derive):
    store = tmp_path / "store"
    shutil.copytree(world / "store", store)
    made = {"filter": ("datasets", "filter", "d@v1", "--where", "length > 0"),
            "split-train": ("datasets", "split", "d@v1", "--fractions", "0.5,0.5", "--seed", "7"),
            "merge": ("datasets", "merge", "n@v1", "d@v1", "--as", "m"),   # d's ids shifted past n's
            "compact": ("datasets", "compact", "d@v1", "--target-mb", "100"),
            "same": None}[derive]
    if derive == "merge":
        r = cli("collect", "--policy", "rule", "--episodes", "4", "--num-envs", "4", "--dataset", "n",
                "--seed", "900", "--store", store, "--no-progress")
        assert r.returncode == 0, r.stderr
    version = "d@v1"
    if made is not None:
        r = cli(*made, "--store", store)
        assert r.returncode == 0, r.stderr
        version = r.stdout.split()[0]
    artifact = world / "fit" / "predictor.safetensors"
    r = cli("predictor-report", "--predictor", artifact, "--dataset", version, "--store", store, "--out",
            tmp_path / "rep", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    overlap = report["training_overlap"]
    assert overlap["known"] and overlap["trained_on"] == "d@v1"
    if derive == "same":
        assert report["split"].startswith("test") and overlap["seen_episodes"] >= 10  # train + val: 14 of 16
    else:
        assert report["split"].startswith("unseen") and overlap["seen_episodes"] > 0
        scored = overlap["episodes"] - overlap["seen_episodes"]
        assert f"{scored} of {overlap['episodes']} episodes" in report["split"]
        r = cli("predictor-report", "--predictor", artifact, "--dataset", version, "--store", store, "--out",
                tmp_path / "rep2", "--include-seen", "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["windows"] > report["windows"]


def test_a_report_on_nothing_but_seen_episodes_says_so(world, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(world / "store", store)
    from safelane.datasets.store import DatasetStore
    from safelane.datasets.windows import split_episodes
    from safelane.predictor.artifact import FrozenPredictor

    meta = FrozenPredictor.load(world / "fit" / "predictor.safetensors").metadata

    ids = DatasetStore(store).episodes("d@v1").column("episode_id").to_numpy()
    train, _, _ = split_episodes(ids, tuple(meta["split"]), meta["split_seed"])
    where = " and ".join(f"episode_id != {e}" for e in sorted(set(ids) - set(train)))
    r = cli("datasets", "filter", "d@v1", "--where", where, "--as", "seen", "--store", store)
    assert r.returncode == 0, r.stderr
    artifact = world / "fit" / "predictor.safetensors"
    line = assert_one_line_error(cli("predictor-report", "--predictor", artifact, "--dataset", "seen",
                                     "--store", store, "--out", tmp_path / "rep"))
    assert "--include-seen" in line and not (tmp_path / "rep").exists()


# --- 12. messages --------------------------------------------------------------------------------------

@pytest.mark.parametrize("number", ["١", "٣.5", "1e١", "１", "\u22121"])
def test_a_where_number_in_another_script_is_refused(world, number):
    line = assert_one_line_error(cli("datasets", "episodes", "d@v1", "--where", f"return > {number}",
                                     "--store", world / "store"))
    assert "cannot read" in line


def test_ray_lines_stay_off_stdout_where_the_version_id_is(tmp_path):
    pytest.importorskip("ray")
    r = cli("collect", "--dataset", "r", "--episodes", "10", "--episodes-per-shard", "4", "--num-envs", "2",
            "--policy", "rule", "--no-progress", "--store", tmp_path / "s", "--backend", "ray",
            "--workers", "1", env={"SAFELANE_CRASH_ONCE": str(tmp_path / "once")}, crash="collect:shard:2")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "once").exists()                  # a worker was killed and its task retried
    assert r.stdout == "r@v1\n", r.stdout
