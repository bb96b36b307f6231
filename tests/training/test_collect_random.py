"""``collect --policy random`` (uniform actions, the coverage of ε = 1) and ``record --no-progress``."""

import numpy as np
import pytest

import safelane

from ..conftest import run_cli


def test_random_collects_uniform_actions_of_propensity_one_eighth(tmp_path):
    store = tmp_path / "store"
    args = ("collect", "--policy", "random", "--episodes", "24", "--num-envs", "8", "--dataset", "rnd",
            "--store", store, "--propensity", "--no-progress")
    assert run_cli(*args).returncode == 0
    frame = safelane.open_dataset("rnd", store=str(store)).to_pandas()
    counts = np.bincount(frame["policy_action"], minlength=8)
    expected = len(frame) / 8  # a chi-square test of uniformity at the 0.1 % level (7 degrees of freedom)
    assert ((counts - expected) ** 2 / expected).sum() < 24.3, counts
    assert (frame["policy_prob"] == 0.125).all() and (frame["override"] == 0).all()
    manifest = safelane.open_store(str(store)).manifest("rnd@v1")
    assert manifest.provenance["policy"] == "random"
    again = run_cli(*args[:8], "rnd2", *args[9:])
    assert again.returncode == 0  # seeded: the same actions again
    other = safelane.open_dataset("rnd2", store=str(store)).to_pandas()
    assert other["policy_action"].tolist() == frame["policy_action"].tolist()


@pytest.mark.parametrize("extra", [("--epsilon", "0.5"), ("--counterfactual", "oracle:2")])
def test_random_refuses_what_it_cannot_mean_in_one_line(tmp_path, extra):
    r = run_cli("collect", "--policy", "random", "--episodes", "2", "--dataset", "rnd", "--store",
                tmp_path / "s", *extra)
    assert r.returncode == 2 and "policy random takes every action uniformly at random" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "s").exists()


def test_record_takes_no_progress(tmp_path):
    r = run_cli("record", "--policy", "rule", "--episodes", "1", "--traffic", "5", "--format", "gif", "--out",
                tmp_path / "v", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert r.stderr == "" and r.stdout.count(".gif") == 1
