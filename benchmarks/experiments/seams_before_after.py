"""Issue 25's reproductions against two checkouts side by side: data loss, silent corruption, bombs.

Each case runs the command line of a checkout in fresh processes (the checkout is put first on
``PYTHONPATH`` as ``safelane``) and reports its exit status, what ``datasets validate`` says after
it, and the peak memory of the process that read the input::

    git worktree add /tmp/base 92c04c8
    python benchmarks/experiments/seams_before_after.py --checkout /tmp/base --checkout .

Cases: ``gc`` (a ``filter --as f`` stopped just before its manifest, ``datasets gc --older-than 30m``
beside it, then let go), ``push`` (a pushed data file corrupted, the manifest removed as if the copy
had been interrupted, pushed again), ``yaml`` (a 350-byte alias bomb inside the ``traffic`` list of
an ``evaluate --config``; killed after 30 s) and ``mcap`` (an exported MCAP whose first chunk is a
zstd frame claiming 1 GiB).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MAIN = "import sys; from safelane.cli import main; sys.exit(main(sys.argv[1:]))"
STOP_BEFORE_MANIFEST = (
    "import os, signal, sys\n"
    "import safelane.datasets.store as s\n"
    "def stop(name):\n"
    "    if name == 'store:before-manifest':\n"
    "        os.kill(os.getpid(), signal.SIGSTOP)\n"
    "s.crash_point = stop\n" + MAIN.replace("; ", "\n")
)


def safelane(env: dict, *args, timeout: float = 600) -> tuple[int, str]:
    """Run the checkout's CLI; (exit status, stdout and stderr)."""
    proc = subprocess.run(
        [sys.executable, "-c", MAIN, *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return proc.returncode, (proc.stdout + proc.stderr).strip()


def measured(env: dict, *args, timeout: float = 600) -> tuple[int, str, float]:
    """Like :func:`safelane` (its output's first line), with the peak RSS from GNU time, MB."""
    proc = subprocess.run(
        ["/usr/bin/time", "-f", "%M", "timeout", str(timeout), sys.executable, "-c", MAIN, *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
    )
    rss = float(proc.stderr.strip().splitlines()[-1]) / 1024
    return proc.returncode, (proc.stdout + proc.stderr).strip().splitlines()[0], rss


def age(root: Path, seconds: float = 7200) -> None:
    old = time.time() - seconds
    for p in root.rglob("*"):
        if p.is_file():
            os.utime(p, (old, old))


def case_gc(env: dict, work: Path, source: Path) -> str:
    store = work / "gc"
    subprocess.run(["cp", "-r", str(source), str(store)], check=True)
    age(store)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            STOP_BEFORE_MANIFEST,
            "datasets",
            "filter",
            "d@v1",
            "--where",
            "length > 0",
            "--as",
            "f",
            "--store",
            str(store),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    while Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "T":
        time.sleep(0.05)
    gc = safelane(env, "datasets", "gc", "--older-than", "30m", "--store", store)
    os.kill(proc.pid, signal.SIGCONT)
    proc.communicate()
    valid = safelane(env, "datasets", "validate", "f@v1", "--store", store)
    return f"gc: {gc[1].splitlines()[0]}; filter exit {proc.returncode}; validate exit {valid[0]}"


def case_push(env: dict, work: Path, source: Path) -> str:
    dst = work / "push"
    safelane(env, "datasets", "push", "d@v1", "--to", dst, "--store", source)
    victim = sorted((dst / "d" / "files").iterdir())[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    (dst / "d" / "manifests" / "v1.json").unlink()
    pushed = safelane(env, "datasets", "push", "d@v1", "--to", dst, "--store", source)
    valid = safelane(env, "datasets", "validate", "d@v1", "--store", dst)
    return f"push exit {pushed[0]}; validate exit {valid[0]}"


def case_yaml(env: dict, work: Path, source: Path) -> str:
    levels = [
        f"&{chr(97 + i)} [" + ",".join([f"*{chr(96 + i)}"] * 10 if i else ["5"] * 10) + "]" for i in range(9)
    ]
    config = work / "bomb.yaml"
    config.write_text("traffic:\n" + "".join(f"  - {level}\n" for level in levels))
    code, out, rss = measured(
        env, "evaluate", "--policy", "rule", "--config", config, "--out", work / "e", timeout=30
    )
    return (
        f"{config.stat().st_size} B: exit {code} ({'killed at 30 s' if code == 124 else out[-90:]}), "
        f"peak {rss:.0f} MB"
    )


def case_mcap(env: dict, work: Path, source: Path) -> str:
    import dataclasses

    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    exported = work / "drive.mcap"
    safelane(env, "datasets", "export-mcap", "d@v1", "--episodes", "0", "--out", exported, "--store", source)
    compressor = zstandard.ZstdCompressor(level=19).compressobj(size=1 << 30)
    bomb = b"".join(compressor.compress(b"\0" * (1 << 20)) for _ in range(1024)) + compressor.flush()
    builder, done = RecordBuilder(), False
    with open(exported, "rb") as fh:
        for record in StreamReader(fh, emit_chunks=True).records:
            if isinstance(record, Chunk) and not done:
                record, done = dataclasses.replace(record, data=bomb, uncompressed_size=1 << 30), True
            record.write(builder)
    crafted = work / "bomb.mcap"
    crafted.write_bytes(b"\x89MCAP0\r\n" + bytes(builder.end()) + b"\x89MCAP0\r\n")
    code, out, rss = measured(
        env, "datasets", "import-mcap", crafted, "--dataset", "imp", "--store", work / "s"
    )
    said = out.split(": ", 2)[-1][:70]
    return f"{crafted.stat().st_size / 1e3:.0f} KB: exit {code}, peak {rss:.0f} MB ({said})"


CASES = {"gc": case_gc, "push": case_push, "yaml": case_yaml, "mcap": case_mcap}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkout", action="append", required=True, help="a safelane checkout (repeat)")
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated: " + ", ".join(CASES))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="seams-") as scratch:
        for checkout in args.checkout:
            link = Path(scratch) / f"path-{len(os.listdir(scratch))}"
            link.mkdir()
            (link / "safelane").symlink_to(Path(checkout).resolve())
            env = {**os.environ, "PYTHONPATH": str(link)}
            work = Path(tempfile.mkdtemp(dir=scratch))
            source = work / "store"
            safelane(
                env,
                "collect",
                "--policy",
                "rule",
                "--episodes",
                "12",
                "--num-envs",
                "4",
                "--dataset",
                "d",
                "--store",
                source,
                "--no-progress",
            )
            for name in args.cases.split(","):
                print(
                    f"{Path(checkout).resolve().name:>10}  {name:>4}  {CASES[name](env, work, source)}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
