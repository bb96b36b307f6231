"""Tampering matrix: every file the project reads x {flip a byte, truncate, wrong type, wrong schema,
absurd size} x each command that reads it -> one line on stderr, exit 2, nothing written.

``datasets validate`` is the one reader whose job is to report damage: it must exit non-zero and
name the problem (exit 1 with its list, or exit 2 with one line). Each case runs the real command
line in a subprocess on its own copy of the files it needs.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ROOT, built_once, cli, killed, tree

pytestmark = pytest.mark.slow

KINDS = ("flip", "truncate", "wrong_type", "wrong_schema", "absurd_size")
TRAIN = ["train-agent", "--safety", "handcrafted", "--episodes", "3", "--eval-every", "2",
         "--eval-episodes", "2", "--checkpoint-every", "200", "--no-progress"]
REPRODUCE = ["reproduce", "--episodes", "3", "--collect-episodes", "12", "--eval-episodes", "10",
             "--seeds", "1", "--no-progress"]
ITERATE = ["iterate", "--iterations", "1", "--episodes-per-iteration", "3", "--collect-episodes", "12",
           "--fit-epochs", "1", "--eval-episodes", "5", "--no-progress"]
FIT = ["--history", "4", "--horizon", "2", "--max-epochs", "1", "--hidden", "8", "--no-progress"]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A store with a version and its child, a trained run, a predictor, an MCAP and two stage records."""
    return built_once(tmp_path_factory, "tamper-world", make_world)


def make_world(w: Path) -> None:
    steps = [
        ("collect", "--policy", "rule", "--episodes", "20", "--num-envs", "4", "--dataset", "d", "--store",
         w / "store", "--no-progress"),
        ("collect", "--policy", "rule", "--episodes", "4", "--num-envs", "4", "--dataset", "d", "--parent",
         "d", "--seed", "100", "--store", w / "store", "--no-progress"),
        (*TRAIN, "--run-dir", w / "run"),
        ("fit-rnn", "--dataset", "d@v1", "--store", w / "store", "--run-dir", w / "pred", *FIT),
        ("datasets", "export-mcap", "d@v1", "--episodes", "0,1", "--out", w / "drive.mcap", "--store",
         w / "store"),
    ]
    for args in steps:
        r = cli(*args)
        assert r.returncode == 0, (args, r.stderr)
    assert killed(cli(*REPRODUCE, "--out", w / "repro", crash="stage:collect"))
    assert killed(cli(*ITERATE, "--run-dir", w / "loop", crash="stage:dataset"))


def data_file(w: Path) -> Path:
    """The data file of d@v1 (which d@v2 inherits)."""
    manifest = json.loads((w / "store" / "d" / "manifests" / "v1.json").read_text())
    return w / "store" / "d" / manifest["files"][0]["path"]


def episode_index_file(w: Path) -> Path:
    """The episode index of d@v1's data file."""
    manifest = json.loads((w / "store" / "d" / "manifests" / "v1.json").read_text())
    return w / "store" / "d" / "index" / f"{manifest['files'][0]['index_sha256']}.parquet"


def checkpoint_arrays_file(w: Path) -> Path:
    return next((w / "run").glob("checkpoint-*.safetensors"))


FILES = {  # name -> (path in the world, its format)
    "manifest": (lambda w: w / "store" / "d" / "manifests" / "v2.json", "json"),
    "data_file": (data_file, "parquet"),
    "episode_index": (episode_index_file, "parquet"),
    "run_config": (lambda w: w / "run" / "config.json", "json"),
    "checkpoint_pointer": (lambda w: w / "run" / "checkpoint.json", "json"),
    "checkpoint_arrays": (checkpoint_arrays_file, "safetensors"),
    "metrics_csv": (lambda w: w / "run" / "metrics.csv", "csv"),
    "predictor": (lambda w: w / "pred" / "predictor.safetensors", "artifact"),
    "predictor_sha256": (lambda w: w / "pred" / "predictor.safetensors.sha256", "sidecar"),
    "mcap": (lambda w: w / "drive.mcap", "mcap"),
    "stages_json": (lambda w: w / "repro" / "stages.json", "json"),
    "iterate_json": (lambda w: w / "loop" / "iterate.json", "json"),
}

READERS = {  # file name -> commands that read it ({w} is the tampered world)
    "manifest": [("datasets", "show", "d@v2", "--store", "{w}/store"),
                 ("datasets", "validate", "d@v2", "--store", "{w}/store"),
                 ("fit-rnn", "--dataset", "d@v2", "--store", "{w}/store", "--run-dir", "{w}/fit2", *FIT),
                 ("collect", "--policy", "rule", "--episodes", "2", "--num-envs", "2", "--dataset", "d",
                  "--parent", "d@v2", "--store", "{w}/store", "--no-progress")],
    "data_file": [("datasets", "validate", "d@v2", "--store", "{w}/store"),
                  ("fit-rnn", "--dataset", "d@v1", "--store", "{w}/store", "--run-dir", "{w}/fit2", *FIT),
                  ("datasets", "export-mcap", "d@v1", "--out", "{w}/x.mcap", "--store", "{w}/store")],
    "episode_index": [("datasets", "validate", "d@v2", "--store", "{w}/store"),
                      ("datasets", "episodes", "d@v1", "--store", "{w}/store"),
                      ("datasets", "filter", "d@v2", "--where", "not collision", "--as", "f", "--store",
                       "{w}/store"),
                      ("datasets", "export-mcap", "d@v1", "--episodes", "0", "--out", "{w}/x.mcap", "--store",
                       "{w}/store")],
    "run_config": [(*TRAIN[:4], "4", *TRAIN[5:], "--run-dir", "{w}/run", "--resume"),
                   ("evaluate", "--agent", "{w}/run", "--episodes", "5", "--out", "{w}/ev", "--no-progress"),
                   ("collect", "--agent", "{w}/run", "--episodes", "2", "--dataset", "e", "--store",
                    "{w}/store2", "--no-progress")],
    "predictor": [("predictor-report", "--predictor", "{w}/pred/predictor.safetensors", "--dataset", "d@v1",
                   "--store", "{w}/store", "--out", "{w}/rep"),
                  ("train-agent", "--safety", "both", "--predictor", "{w}/pred/predictor.safetensors",
                   "--episodes", "2", "--run-dir", "{w}/both", "--no-progress"),
                  ("fit-rnn", "--dataset", "d@v1", "--init-from", "{w}/pred/predictor.safetensors", "--store",
                   "{w}/store", "--run-dir", "{w}/ft", *FIT)],
    "mcap": [("datasets", "import-mcap", "{w}/drive.mcap", "--dataset", "imp", "--store", "{w}/store3")],
    "stages_json": [(*REPRODUCE, "--out", "{w}/repro")],
    "iterate_json": [(*ITERATE, "--run-dir", "{w}/loop")],
}
READERS["checkpoint_pointer"] = READERS["checkpoint_arrays"] = READERS["run_config"]
READERS["metrics_csv"] = READERS["run_config"][:1]
READERS["predictor_sha256"] = READERS["predictor"][:1]
NEEDS = {"data_file": ["store"], "episode_index": ["store"], "manifest": ["store"],
         "predictor": ["pred", "store"],
         "predictor_sha256": ["pred", "store"], "mcap": ["drive.mcap"], "stages_json": ["repro"],
         "iterate_json": ["loop"]}


def _resign(path: Path, data: bytes) -> None:
    """Write ``data`` and make every hash that vouches for ``path`` match it (a deliberate tamper)."""
    import hashlib

    path.write_bytes(data)
    digest = hashlib.sha256(data).hexdigest()
    if path.suffix == ".parquet" and path.parent.name == "index":
        new = path.with_name(f"{digest}.parquet")
        path.rename(new)
        for manifest in (path.parents[1] / "manifests").glob("v*.json"):
            manifest.write_text(manifest.read_text().replace(path.stem, digest))
    elif path.suffix == ".parquet":
        new = path.with_name(f"{digest}.parquet")
        path.rename(new)
        for manifest in (path.parents[1] / "manifests").glob("v*.json"):
            m = json.loads(manifest.read_text())
            for f in m["files"]:
                if f["path"] == f"files/{path.name}":
                    f.update(path=f"files/{new.name}", sha256=digest, bytes=len(data))
            manifest.write_text(json.dumps(m))
    elif path.name.startswith("checkpoint-"):
        pointer = path.parent / "checkpoint.json"
        m = json.loads(pointer.read_text())
        m.update(sha256=digest, bytes=len(data))
        pointer.write_text(json.dumps(m))
    elif path.suffix == ".safetensors":
        Path(f"{path}.sha256").write_text(f"{digest}  {path.name}\n")


def _safetensors_with(path: Path, change) -> bytes:
    from safetensors import safe_open
    from safetensors.numpy import save

    with safe_open(str(path), framework="np") as fh:
        meta = fh.metadata() or {}
        arrays = {k: fh.get_tensor(k) for k in fh.keys()}
    meta, arrays = change(meta, arrays)
    return save(arrays, metadata=meta)


def _artifact_meta(update):
    def change(meta, arrays):
        m = json.loads(meta["safelane.predictor"])
        update(m)
        return {"safelane.predictor": json.dumps(m)}, arrays
    return change


def tamper(path: Path, fmt: str, kind: str) -> None:
    data = path.read_bytes()
    if kind == "flip":
        b = bytearray(data)
        b[len(b) // 2] ^= 0xFF
        path.write_bytes(bytes(b))
    elif kind == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "wrong_type":
        path.write_bytes(b"[1, 2, 3]\n" if fmt == "json" else b'{"not": "this kind of file"}\n')
    elif kind == "wrong_schema":
        _wrong_schema(path, fmt, data)
    else:
        _absurd(path, fmt)


def _wrong_schema(path: Path, fmt: str, data: bytes) -> None:
    if fmt == "json":
        obj = json.loads(data)
        obj[next(iter(obj))] = {"unexpected": ["shape"]}  # the first field, of another type
        path.write_text(json.dumps(obj))
    elif fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        sink = pa.BufferOutputStream()
        pq.write_table(pa.table({"episode_id": [0, 0], "x": [1.0, 2.0]}), sink)
        _resign(path, sink.getvalue().to_pybytes())
    elif fmt == "safetensors":
        _resign(path, _safetensors_with(path, lambda m, a: (m, {k: v.reshape(-1) for k, v in a.items()})))
    elif fmt == "artifact":
        _resign(path, _safetensors_with(path, _artifact_meta(lambda m: m.update(split="all", history=999))))
    elif fmt == "csv":
        lines = data.decode().splitlines()
        path.write_text("\n".join([lines[0].replace("collision", "crashed"), *lines[1:]]) + "\n")
    elif fmt == "sidecar":
        path.write_text("not-a-digest  predictor.safetensors\n")
    else:  # mcap: a valid file whose steps are out of order is built in tests/datasets
        path.write_bytes(data.replace(b'"step": 1', b'"step": 7').replace(b'"step":1', b'"step":7'))
        _resign(path, path.read_bytes())


def _absurd(path: Path, fmt: str) -> None:
    if fmt == "artifact":
        _resign(path, _safetensors_with(path, _artifact_meta(lambda m: m.update(hidden=10_000_000))))
    else:  # the file grows to 200 MiB (sparse), beyond anything safelane writes for it
        with open(path, "ab") as fh:
            fh.truncate(200 << 20)


CASES = [(f, k, i) for f in FILES for k in KINDS for i in range(len(READERS[f]))
         if not (f == "mcap" and k == "wrong_schema")]


@pytest.mark.parametrize("name, kind, reader", CASES, ids=[f"{f}-{k}-{i}" for f, k, i in CASES])
def test_tampered_file_is_refused_in_one_line(world, tmp_path, name, kind, reader):
    w = tmp_path / "w"
    w.mkdir()
    for part in NEEDS.get(name, ["run"]):
        src = world / part
        (shutil.copytree if src.is_dir() else shutil.copy2)(src, w / part)
    if name in ("predictor", "predictor_sha256") or "store" in str(READERS[name][reader]):
        if not (w / "store").exists():
            shutil.copytree(world / "store", w / "store")
    path_of, fmt = FILES[name]
    tamper(path_of(w), fmt, kind)
    before = tree(w)
    args = [a.format(w=w) if isinstance(a, str) else str(a) for a in READERS[name][reader]]
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True,
                       timeout=600)
    assert "Traceback" not in r.stderr, r.stderr
    if args[:2] == ["datasets", "validate"] and r.returncode == 1:
        assert "problem" in r.stdout, r.stdout
    else:
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2 and len(lines) == 1 and "error" in lines[0], (r.returncode, r.stderr)
    assert tree(w) == before, "a refused command wrote files"
