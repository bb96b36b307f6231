import pytest

from safelane.rl.highway.config import HighwayConfig, TrafficConfig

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


def run_cli(*args) -> CliResult:
    """Run ``safelane ARGS`` in this process (``cli.main``), capturing stdout and stderr."""
    import contextlib
    import io

    from safelane.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return CliResult(code, out.getvalue(), err.getvalue())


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
