"""What benchmarks record about the machine: the CPU and the BLAS kernels numba's products run on."""

import os

from safelane.core.provenance import blas_kernels, cpu_model


def test_the_blas_kernels_are_those_openblas_runs():
    kernels = blas_kernels()
    assert kernels and kernels != "unknown"
    asked = os.environ.get("OPENBLAS_CORETYPE")
    if asked:  # this machine's environment asks for a kind; OpenBLAS reports that kind
        assert kernels.lower() == asked.lower()


def test_the_cpu_model_is_named():
    assert cpu_model().strip()
