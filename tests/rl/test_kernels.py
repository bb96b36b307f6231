"""A first run that finds numba's kernels not compiled says so before it starts."""

from safelane.rl import kernels

from ..conftest import run_cli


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
