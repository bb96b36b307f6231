"""Progress lines count the rate from the first finished item; a first run says its kernels compile."""

import io

from safelane.core import kernels, progress
from safelane.core.progress import LineProgress

from ..conftest import run_cli


def test_a_slow_start_does_not_inflate_the_eta(monkeypatch):
    clock = iter([0.0, 60.0, 61.0, 62.0])   # 60 s of compiling before the first episode
    monkeypatch.setattr(progress.time, "monotonic", lambda: next(clock))
    bar = LineProgress(100, "train none", "ep", every_s=1e9, stream=io.StringIO())
    for _ in range(3):
        bar.update(1)    # at 60, 61 and 62 s: one episode a second since the first
    assert bar.line(62.0).split(", ")[1:3] == ["1.0 ep/s", "ETA 1m37s"]   # not 0.05 ep/s, ETA 34 min


def test_a_first_run_says_its_kernels_compile(monkeypatch, tmp_path):
    assert kernels.kernels_cached()                  # make install compiled them ahead
    import numba

    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path))
    assert not kernels.kernels_cached()
    monkeypatch.setattr(kernels, "kernels_cached", lambda root=None: False)
    r = run_cli("simulate", "--episodes", "2", "--num-envs", "2", "--traffic", "5:9")
    assert r.returncode == 0 and kernels.COMPILE_NOTICE in r.stderr
    r = run_cli("simulate", "--episodes", "2", "--num-envs", "2", "--traffic", "5:9", "--no-progress")
    assert kernels.COMPILE_NOTICE not in r.stderr
