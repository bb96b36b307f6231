"""Fixtures and settings every test package shares.

``make test`` runs the suite on pytest-xdist workers, one per core (``-n auto``). A worker's numba,
torch and BLAS threads are then pinned to its share of the cores: on 2 cores, two workers with two
threads each oversubscribed them (the warm suite took 3 min 35 s and 411 CPU-seconds, against 2 min
21 s and 266 pinned; 2026-12-21). The variables are set before anything imports numba or torch, and a
test's subprocesses inherit them; a variable the caller set is kept.
"""

import os
from collections import Counter
from pathlib import Path

import pytest

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")
"""The thread counts of torch (OpenMP), MKL, OpenBLAS and numba."""


CALLER_SET = frozenset(name for name in THREAD_VARIABLES if name in os.environ)
"""The thread variables the caller had set (kept as they are)."""


def _share_the_cores_between_workers() -> None:
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        threads = str(max(1, len(os.sched_getaffinity(0)) // workers))
        for name in THREAD_VARIABLES:
            os.environ.setdefault(name, threads)


_share_the_cores_between_workers()

from safelane.rl.highway.config import HighwayConfig, TrafficConfig  # noqa: E402

QUIET_TRAFFIC = TrafficConfig(lane_change_rate_per_s=0.0, blocked_lane_change_rate_per_s=0.0,
                              hard_brake_rate_per_s=0.0)


@pytest.fixture
def quiet_config() -> HighwayConfig:
    """Traffic that never changes lanes or brakes at random: constant speed on a free road."""
    return HighwayConfig(traffic=QUIET_TRAFFIC)


class CliResult:
    """What one in-process ``safelane`` command returned and printed."""

    def __init__(self, returncode: int, stdout: str, stderr: str) -> None:
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def default_sigint() -> None:
    """``preexec_fn`` of a child that a test sends Ctrl-C: SIGINT at its default, as a terminal starts it.

    A process inherits an ignored SIGINT (a shell's background job, ``nohup``, a CI runner may start the
    suite so), and Python then installs no KeyboardInterrupt handler: the child would ignore the test's
    SIGINT and finish (exit 0), as it should when its user asked for that.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_cli(*args) -> CliResult:
    """Run ``safelane ARGS`` in this process (``cli.main``), capturing stdout and stderr."""
    import contextlib
    import io

    from safelane.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return CliResult(code, out.getvalue(), err.getvalue())


def run_docs_section(page: str, start: str, stop: str) -> dict:
    """Run a docs page's section as written, in the working directory: its console lines, then its Python.

    ``start`` and ``stop`` are the headings around it (``docs/PAGE``); returns the Python's namespace.
    """
    import re
    import shlex

    text = (Path(__file__).resolve().parents[1] / "docs" / page).read_text()
    section = text[text.index(start):text.index(stop)]
    (console,) = re.findall(r"```console\n(.*?)```", section, re.S)
    for line in console.strip().splitlines():
        r = run_cli(*shlex.split(line)[1:])
        assert r.returncode == 0, (line, r.stderr)
    (code,) = re.findall(r"```python\n(.*?)```", section, re.S)
    scope: dict = {}
    exec(compile(code, f"docs/{page}", "exec"), scope)  # noqa: S102 - our own docs
    return scope


def publish(store, name: str, episodes: int, seed: int, mutate=None, oracle_samples=0) -> str:
    """Record ``episodes`` rule-policy episodes (``seed``) into ``store`` and publish them as ``name``.

    One data file; ``mutate(columns)`` may alter the columns first; ``oracle_samples`` adds the oracle
    columns (horizon 5).
    """
    from safelane.datasets.rollouts import episodes_to_columns, statistics
    from safelane.rl.agent.oracle import Oracle
    from safelane.rl.agent.rollout import record_episodes
    from safelane.rl.highway.policies import RulePolicy

    cfg = HighwayConfig()
    oracle = Oracle(RulePolicy(cfg), oracle_samples, horizon=5, seed=seed) if oracle_samples else None
    eps = record_episodes(RulePolicy(cfg), episodes, cfg, num_envs=episodes, seed=seed, oracle=oracle)
    columns, bounds = episodes_to_columns(eps, 0)
    if mutate is not None:
        mutate(columns)
    entry = store.write_file(name, columns, bounds)
    provenance = {"highway": cfg.to_dict()}
    if oracle_samples:
        provenance["oracle"] = {"samples": oracle_samples, "horizon": 5, "seed": seed}
    return store.publish(name, [entry], [], statistics(columns), provenance, "2026-01-01T00:00:00+00:00")


@pytest.fixture(scope="session")
def rollout_store(tmp_path_factory):
    """A store holding ``roll@v1`` (24 rule episodes, seed 0) and ``other@v1`` (12, seed 500).

    Built once per session (per xdist worker); tests only read it.
    """
    from safelane.datasets.store import DatasetStore

    root = tmp_path_factory.mktemp("rollouts")
    store = DatasetStore(root)
    publish(store, "roll", 24, seed=0)
    publish(store, "other", 12, seed=500)
    return root


@pytest.fixture(scope="session")
def s3_server():
    """A real S3-compatible server (moto's server mode) on 127.0.0.1 for the session, stopped after.

    Yields its endpoint URL. AWS credentials and region point at it for the session (moto accepts any
    credentials); each test makes its own bucket.
    """
    import logging
    import os

    moto_server = pytest.importorskip("moto.server")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    names = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION", "AWS_ENDPOINT_URL")
    saved = {k: os.environ.get(k) for k in names}
    os.environ.update(AWS_ACCESS_KEY_ID="testing", AWS_SECRET_ACCESS_KEY="testing",
                      AWS_DEFAULT_REGION="us-east-1")
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    os.environ["AWS_ENDPOINT_URL"] = f"http://{host}:{port}"
    try:
        yield f"http://{host}:{port}"
    finally:
        server.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def bucket(s3_server, request):
    """A fresh bucket on the test server; yields ``s3://NAME``."""
    import re

    import boto3

    name = re.sub(r"[^a-z0-9-]", "-", request.node.name.lower())[:50].strip("-") + "-b"
    boto3.client("s3", endpoint_url=s3_server).create_bucket(Bucket=name)
    return f"s3://{name}"


@pytest.fixture(scope="session")
def ray_runtime():
    """One real Ray runtime (2 CPUs, no dashboard) for the test session, shut down after.

    Yields its address: commands run in this process use it as it is; a subprocess joins it with
    ``--ray-address``.
    """
    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


# --- the fault suite's tally (here so that pytest-xdist's controller, which collects nothing, has it) ---
FAULT_MATRICES = ("crash", "tamper", "concurrent", "bad_input", "seams", "trust")
"""The matrices of the fault suite (``tests/faults``), in the order the summary prints them."""

MODULE_MATRIX = {"test_crash_points": "crash", "test_tampering": "tamper",
                 "test_concurrency": "concurrent", "test_bad_input": "bad_input",
                 "test_store_seams": "seams", "test_content_seams": "seams", "test_run_seams": "seams",
                 "test_trust_boundaries": "trust", "test_trust_boundaries_stores": "trust"}
"""Which matrix each test module of ``tests/faults`` counts toward."""

_tally: dict[str, Counter] = {m: Counter() for m in FAULT_MATRICES}


def pytest_runtest_logreport(report):
    """Count each case of a fault matrix once: tried, and held if it passed."""
    module = Path(report.nodeid.split("::")[0]).stem
    matrix = MODULE_MATRIX.get(module)
    if matrix is None or (report.when != "call" and not (report.when == "setup" and report.failed)):
        return
    _tally[matrix]["tried"] += 1
    _tally[matrix]["held"] += report.passed


def pytest_terminal_summary(terminalreporter):
    """Print the fault-matrix counts."""
    if not any(_tally[m]["tried"] for m in FAULT_MATRICES):
        return
    terminalreporter.section("fault suite")
    for m in FAULT_MATRICES:
        if _tally[m]["tried"]:
            terminalreporter.write_line(f"{m}: {_tally[m]['held']} of {_tally[m]['tried']} cases held")
