"""Whether numba's kernels are compiled on this machine yet, and the notice a first run prints.

numba compiles each kernel on its first call and caches it on disk (beside its source in
``__pycache__``, or under ``NUMBA_CACHE_DIR``); ``make install`` fills that cache ahead (``make
compile``). A run that finds it empty spends its first minute compiling, which a progress line would
otherwise read as a slow start.
"""

from __future__ import annotations

from pathlib import Path

SENTINELS = (("rl/highway", "kernel."), ("rl/agent", "ddqn."))
"""(package directory, module prefix) of kernels every simulating or training command compiles."""

COMPILE_NOTICE = ("compiling the simulator's and learner's kernels first (once per machine, about a minute; "
                  "`make compile` does it at install); the rate and ETA count from the first finished item")
"""What a command prints before compiling."""


def kernels_cached(root: Path | None = None) -> bool:
    """Whether numba's on-disk cache holds an index of the simulator's and the learner's kernels.

    Args:
        root: the package's directory (default: this installation's).
    """
    import numba

    root = Path(__file__).resolve().parents[1] if root is None else Path(root)
    cache_dir = numba.config.CACHE_DIR
    for package, prefix in SENTINELS:
        where = Path(cache_dir) if cache_dir else root / package / "__pycache__"
        if not any(where.rglob(f"{prefix}*.nbi")):
            return False
    return True
