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
