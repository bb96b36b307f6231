"""The test run's own settings: an xdist worker uses its share of the cores, not all of them."""

import os

import pytest

from .conftest import CALLER_SET, THREAD_VARIABLES


def test_an_xdist_worker_pins_its_thread_pools_to_its_share_of_the_cores():
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers < 2:
        pytest.skip("runs on pytest-xdist workers (make test)")
    share = str(max(1, len(os.sched_getaffinity(0)) // workers))
    import numba
    import torch

    assert all(os.environ[name] == share for name in THREAD_VARIABLES if name not in CALLER_SET)
    assert numba.get_num_threads() == int(os.environ["NUMBA_NUM_THREADS"])
    assert torch.get_num_threads() == int(os.environ["OMP_NUM_THREADS"])
