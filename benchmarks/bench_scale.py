"""Scale-out costs in one run: collection inline vs Ray, a 1M-transition version on S3 vs a local
store, and a predictor fit in one process vs DDP over two.

1. **Collect**: ``--episodes`` episodes of a DDQN greedy policy (fresh weights) behind the handcrafted
   shield, in shards of ``--episodes-per-shard`` (one data file each, local store), inline and on a
   local Ray runtime with 1 and 2 workers; transitions/s (median of ``--repeats``). Inline runs with
   numba's threads (both cores in its parallel kernels) and pinned to one thread, as a Ray worker is:
   a worker's throughput is compared with the latter, in all and in steady state (the shards that end
   after every worker has finished one, over the time they took). Ray's start-up
   (``ray.init``) and its per-command cost (actors, a one-shard collect) are timed apart. The
   versions' file hashes are checked equal across backends.
2. **Storage**: one version of >= ``--rows`` transitions written (publish) and read back in full
   (sha256-verified ``read_table``) on a local store and on moto's S3 server on 127.0.0.1 (its own
   process); MB/s of the Parquet bytes.
3. **Fit**: ``fit-rnn --max-epochs 1`` on ``--fit-rows`` transitions, one process vs ``--strategy ddp
   --devices 2`` (gloo), wall time of the command (start-up, one epoch, the report and the artifact).

    .venv/bin/python benchmarks/bench_scale.py [--json benchmarks/figures/scale.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_NUM_THREADS", "1")  # the inline path gets the threads a Ray worker gets

import numba  # noqa: E402

from safelane.datasets.rollouts import episodes_to_columns  # noqa: E402
from safelane.datasets.store import DatasetStore  # noqa: E402
from safelane.rl.agent import qnet  # noqa: E402
from safelane.rl.agent.policy import GreedyQPolicy  # noqa: E402
from safelane.rl.agent.rollout import record_episodes  # noqa: E402
from safelane.rl.highway.config import HighwayConfig  # noqa: E402
from safelane.rl.highway.policies import RulePolicy  # noqa: E402
from safelane.training.runtime.agent_runs import NamedPolicy  # noqa: E402
from safelane.training.runtime.backend import map_shards, plan_shards  # noqa: E402
from safelane.training.runtime.configs import BackendConfig, CollectConfig  # noqa: E402
from safelane.training.stages.collection import record_shard, shard_recorder  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_cli import cpu_model  # noqa: E402


def collect_once(backend: BackendConfig, root: str, named: NamedPolicy, cfg: CollectConfig
                 ) -> tuple[float, int, list[str], float]:
    """Wall seconds, transitions, file hashes and steady transitions/s of one sharded collection.

    Steady: the transitions of the shards that finished after every worker had finished one, over
    the time from that moment to the last shard (start-up and first-shard costs left out).
    """
    shutil.rmtree(root, ignore_errors=True)
    shards = plan_shards(cfg.episodes, cfg.episodes_per_shard, cfg.num_envs, cfg.seed)
    done: list[tuple[float, int]] = []
    start = time.perf_counter()
    parts = map_shards(backend, partial(shard_recorder, root, named, cfg, 0), record_shard, shards,
                       on_result=lambda i, part: done.append((time.perf_counter(), part.entry.rows)))
    wall = time.perf_counter() - start
    warm = min(backend.workers if backend.backend == "ray" else 1, len(done) - 1)
    steady = sum(r for _, r in done[warm:]) / max(done[-1][0] - done[warm - 1][0], 1e-9) if warm else 0.0
    return wall, sum(p.entry.rows for p in parts), [p.entry.sha256 for p in parts], steady


def bench_policy() -> NamedPolicy:
    """The behaviour policy of the collect part: fresh DDQN weights behind the handcrafted shield."""
    return NamedPolicy("bench", GreedyQPolicy(qnet.init_params([0])[0]), True, HighwayConfig())


def side_by_side(root: str, cfg: CollectConfig, start_at: float) -> float:
    """In a process of its own: one inline 1-thread collection starting at ``start_at``; steady rate."""
    numba.set_num_threads(1)
    named = bench_policy()
    collect_once(BackendConfig(), root, named, replace(cfg, episodes=8, num_envs=8))  # load the kernels
    collect_once(BackendConfig(), root, named, cfg)
    time.sleep(max(0.0, start_at - time.time()))
    return collect_once(BackendConfig(), root, named, cfg)[3]


def two_inline_processes(work: Path, cfg: CollectConfig) -> list[float]:
    """Steady transitions/s of two inline 1-thread collectors running at once (no Ray)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    start_at = time.time() + 40.0
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        runs = [pool.submit(side_by_side, str(work / f"side{i}"), cfg, start_at) for i in range(2)]
        return [r.result() for r in runs]


def bench_collect(args, work: Path) -> dict:
    import ray

    named = bench_policy()
    cfg = CollectConfig(dataset="bench", policy="rule", episodes=args.episodes,
                        episodes_per_shard=args.episodes_per_shard, num_envs=args.num_envs)
    tiny = CollectConfig(dataset="bench", policy="rule", episodes=8, num_envs=8)
    root = str(work / "collect")
    collect_once(BackendConfig(), root, named, tiny)  # compile the kernels here
    start = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    init_s = time.perf_counter() - start
    out: dict = {"ray_init_s": round(init_s, 2), "episodes": args.episodes, "shards": len(
        plan_shards(args.episodes, args.episodes_per_shard, args.num_envs, 0))}
    hashes = {}
    try:
        for workers in (1, 2):
            ray_backend = BackendConfig(backend="ray", workers=workers)
            tiny_walls = [collect_once(ray_backend, root, named, tiny)[0] for _ in range(args.repeats)]
            out[f"ray{workers}_per_command_s"] = round(statistics.median(tiny_walls), 2)
        for name, backend in (("inline", BackendConfig()), ("inline_1thread", BackendConfig()),
                              ("ray1", BackendConfig(backend="ray", workers=1)),
                              ("ray2", BackendConfig(backend="ray", workers=2))):
            threads = numba.get_num_threads()
            if name == "inline_1thread":  # what one Ray worker gets
                numba.set_num_threads(1)
            runs = [collect_once(backend, root, named, cfg) for _ in range(args.repeats)]
            numba.set_num_threads(threads)
            walls = [r[0] for r in runs]
            rows = runs[0][1]
            hashes[name] = runs[0][2]
            out[name] = {"wall_s": [round(w, 2) for w in walls], "transitions": rows,
                         "transitions_per_s": round(rows / statistics.median(walls)),
                         "steady_transitions_per_s": round(statistics.median(r[3] for r in runs))}
            print(f"collect {name}: {rows:,} transitions, median {statistics.median(walls):.2f} s "
                  f"({out[name]['transitions_per_s']:,}/s)", flush=True)
    finally:
        ray.shutdown()
    side = [two_inline_processes(work, cfg) for _ in range(args.repeats)]
    out["two_inline_1thread_processes_steady_transitions_per_s"] = [[round(r) for r in pair] for pair in side]
    solo = out["inline_1thread"]["steady_transitions_per_s"]
    out["two_inline_processes_per_process_vs_inline"] = round(
        statistics.median(r for pair in side for r in pair) / solo, 3)
    inline = out["inline_1thread"]["transitions_per_s"]
    for workers in (1, 2):
        name = f"ray{workers}"
        rate = out[name]["transitions_per_s"]
        steady_inline = out["inline_1thread"]["steady_transitions_per_s"]
        out[name]["vs_inline"] = round(rate / inline, 3)
        out[name]["per_worker_vs_inline"] = round(rate / workers / inline, 3)
        out[name]["steady_per_worker_vs_inline"] = round(
            out[name]["steady_transitions_per_s"] / workers / steady_inline, 3)
    out["ray2_vs_inline_all_threads"] = round(out["ray2"]["transitions_per_s"]
                                              / out["inline"]["transitions_per_s"], 3)
    out["same_files_for_every_backend"] = len({tuple(h) for h in hashes.values()}) == 1
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def big_columns(rows: int):
    """Rollouts of the rule policy until there are ``rows`` transitions; columns and bounds."""
    cfg, episodes, seed = HighwayConfig(), [], 0
    while sum(len(e.reward) for e in episodes) < rows:
        episodes += record_episodes(RulePolicy(cfg), 1024, cfg, 256, seed=seed)
        seed += 256
    return episodes_to_columns(episodes, 0)


def bench_storage(args, work: Path) -> dict:
    import boto3

    columns, bounds = big_columns(args.rows)
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    os.environ.update(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench",
                      AWS_DEFAULT_REGION="us-east-1", AWS_ENDPOINT_URL=endpoint)
    out: dict = {}
    try:
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="bench")
        for name, root in (("local", str(work / "store")), ("s3", "s3://bench/store")):
            writes, reads = [], []
            for i in range(args.repeats):
                store = DatasetStore(root)
                start = time.perf_counter()
                entry = store.write_file(f"big{i}", columns, bounds)
                version = store.publish(f"big{i}", [entry], [], {}, {"policy": "bench"}, "bench")
                writes.append(time.perf_counter() - start)
                start = time.perf_counter()
                table = store.read_table(version)
                reads.append(time.perf_counter() - start)
                assert table.num_rows == entry.rows
            mb = entry.bytes / 1e6
            out[name] = {"rows": entry.rows, "mb": round(mb, 1),
                         "publish_mb_per_s": round(mb / statistics.median(writes), 1),
                         "read_mb_per_s": round(mb / statistics.median(reads), 1),
                         "publish_s": [round(w, 2) for w in writes], "read_s": [round(r, 2) for r in reads]}
            print(f"storage {name}: {entry.rows:,} transitions, {mb:.0f} MB: publish "
                  f"{out[name]['publish_mb_per_s']} MB/s, read {out[name]['read_mb_per_s']} MB/s", flush=True)
    finally:
        server.terminate()
        server.wait(timeout=30)
    return out


def bench_fit(args, work: Path) -> dict:
    store = DatasetStore(work / "fit-store")
    columns, bounds = big_columns(args.fit_rows)
    entry = store.write_file("fit", columns, bounds)
    store.publish("fit", [entry], [], {}, {"policy": "bench"}, "bench")
    out: dict = {"rows": entry.rows}
    for name, extra in (("single", []), ("ddp2", ["--strategy", "ddp", "--devices", "2"])):
        walls = []
        for i in range(args.repeats):
            cmd = [sys.executable, "cli.py", "fit-rnn", "--dataset", "fit@v1", "--store",
                   str(work / "fit-store"), "--run-dir", str(work / f"fit-{name}-{i}"), "--max-epochs", "1",
                   "--no-progress", *extra]
            start = time.perf_counter()
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                                  env={**os.environ, "OMP_NUM_THREADS": "1"})
            walls.append(time.perf_counter() - start)
            if proc.returncode != 0:
                raise SystemExit(f"fit-rnn {name} failed: {proc.stderr[-500:]}")
        out[name] = {"wall_s": [round(w, 1) for w in walls], "median_s": round(statistics.median(walls), 1)}
        print(f"fit {name}: median {out[name]['median_s']} s", flush=True)
    out["ddp2_vs_single"] = round(out["single"]["median_s"] / out["ddp2"]["median_s"], 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2048)
    parser.add_argument("--episodes-per-shard", type=int, default=256)
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--fit-rows", type=int, default=200_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", choices=("collect", "storage", "fit"), action="append")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-scale-"))
    report = {"cpu": cpu_model(), "cores": os.cpu_count(), "repeats": args.repeats}
    try:
        for part, run in (("collect", bench_collect), ("storage", bench_storage), ("fit", bench_fit)):
            if args.only is None or part in args.only:
                report[part] = run(args, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
