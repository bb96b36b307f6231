"""``--threads N``: how many cores a command's compiled kernels and torch use.

Agents in lockstep spread over numba's threads (``prange`` over agents), batched simulators over
environments, and torch's intra-op pool runs the predictor. Each agent's and each environment's
arithmetic is done by one thread with one-thread BLAS whatever the count, so simulation and training
give identical results for every ``N`` (``tests/core/test_threads.py`` trains on 1 and 2 threads and
compares the bytes); only the time changes. torch's kernels may split a sum differently across
threads, so a ``fit-rnn`` on another count can differ in float rounding. By default every core is
used (numba's and torch's own default).
"""

from __future__ import annotations

import os
import sys

from safelane.core.errors import ConfigError

THREAD_VARIABLES = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Variables read by numba, torch's OpenMP and MKL when they load (and by child processes)."""


def apply_threads(threads: int) -> int:
    """Use ``threads`` threads from now on in this process and the processes it starts; returns it.

    Libraries not loaded yet read the environment; numba and torch, if already imported, are told
    directly. Raises ConfigError below 1, or above the thread pool numba was started with.
    """
    if threads < 1:
        raise ConfigError(f"threads must be >= 1, got {threads}")
    numba = sys.modules.get("numba")
    if numba is not None and threads > numba.config.NUMBA_NUM_THREADS:
        raise ConfigError(f"threads {threads} exceeds numba's pool of {numba.config.NUMBA_NUM_THREADS} "
                          f"(set NUMBA_NUM_THREADS before starting Python for more)")
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    if numba is not None:
        numba.set_num_threads(threads)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)
    return threads
