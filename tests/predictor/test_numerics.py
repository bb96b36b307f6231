"""MKL's reproducibility mode is pinned by importing the predictor package, unless the user set one."""

import os
import subprocess
import sys

import pytest

PROBE = "import os, safelane.predictor.artifact; print(os.environ['MKL_CBWR'])"


@pytest.mark.parametrize(("given", "expected"), [(None, "AUTO,STRICT"), ("COMPATIBLE", "COMPATIBLE")])
def test_importing_the_predictor_pins_mkl_reproducibility(given, expected):
    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    if given is not None:
        env["MKL_CBWR"] = given
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == expected
