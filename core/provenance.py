"""What a published artefact records about the code that made it."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's processor or machine string.

    Benchmarks record it: results differ between CPU kinds (AMD and Intel round sums differently).
    """
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def blas_kernels() -> str:
    """The kernels of the OpenBLAS that numba's ``np.dot`` calls (scipy's), e.g. ``'Haswell'``; loads it.

    OpenBLAS picks them from the CPU unless ``OPENBLAS_CORETYPE`` says otherwise; one agent's
    Q-network update took 37 us on AVX-512 kernels against 62 us on AVX2 ones (benchmarks/RESULTS.md),
    so benchmarks record which ran.
    """
    import scipy.linalg.cython_blas  # noqa: F401  (the library numba calls)
    from threadpoolctl import threadpool_info

    for lib in threadpool_info():
        if lib.get("internal_api") == "openblas" and "scipy.libs" in lib.get("filepath", ""):
            return str(lib.get("architecture"))
    return "unknown"


def code_version() -> str:
    """The git commit of the code (with '+dirty' if modified), or the package version."""
    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import version

        return f"safelane {version('safelane')}"
