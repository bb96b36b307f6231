"""A first run that finds numba's kernels not compiled says so before it starts."""

from safelane.rl import kernels

from ..conftest import run_cli


def test_the_cache_check_looks_for_the_kernels_index_files(tmp_path, monkeypatch):
    import numba

    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    root = tmp_path / "safelane"
    assert not kernels.kernels_cached(root)
    for package, prefix in kernels.SENTINELS:
        cache = root / package / "__pycache__"
        cache.mkdir(parents=True)
        assert not kernels.kernels_cached(root)     # not until every sentinel module has its index
        (cache / f"{prefix}_step-61.py311.nbi").touch()
    assert kernels.kernels_cached(root)
    elsewhere = tmp_path / "numba-cache"        # NUMBA_CACHE_DIR: numba looks there instead
    elsewhere.mkdir()
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(elsewhere))
    assert not kernels.kernels_cached(root)


def test_a_first_run_says_its_kernels_compile(monkeypatch):
    monkeypatch.setattr(kernels, "kernels_cached", lambda root=None: False)
    r = run_cli("simulate", "--episodes", "2", "--num-envs", "2", "--traffic", "5:9")
    assert r.returncode == 0 and kernels.COMPILE_NOTICE in r.stderr
    r = run_cli("simulate", "--episodes", "2", "--num-envs", "2", "--traffic", "5:9", "--no-progress")
    assert kernels.COMPILE_NOTICE not in r.stderr
