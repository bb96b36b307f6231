"""iterate through the CLI: chained versions and artifacts, carried agent state, exact resumption."""

import json
from pathlib import Path

import numpy as np
import pytest

from safelane import cli
from safelane.datasets.store import DatasetStore
from safelane.predictor.artifact import FrozenPredictor
from safelane.training.runtime.checkpoint import load_checkpoint
from safelane.training.stages import fitting as fitting_module  # iterate imports its fit when it runs

pytestmark = pytest.mark.slow  # end-to-end loops (minutes); `make test-slow` and CI run them

ARGS = ("--iterations", "2", "--episodes-per-iteration", "3", "--collect-episodes", "20",
        "--fit-epochs", "1", "--eval-episodes", "10", "--no-progress")


def run(capsys, *args):
    code = cli.main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """Two iterations without interruption (bootstrap included)."""
    run_dir = tmp_path_factory.mktemp("straight")
    assert cli.main(["iterate", "--run-dir", str(run_dir), *ARGS]) == 0
    return run_dir


def test_versions_and_artifacts_chain_and_the_agent_carries_over(straight):
    state = json.loads((straight / "iterate.json").read_text())
    store = DatasetStore(straight / "store")
    boot = state["bootstrap"]["dataset"]
    first, second = (it["dataset"] for it in state["iterations"])
    assert (boot, first, second) == ("iterate@v1", "iterate@v2", "iterate@v3")
    assert store.manifest(second).parents == [first] and store.manifest(first).parents == [boot]
    m1 = FrozenPredictor.load(state["iterations"][0]["fit"]["artifact"]).metadata
    m2 = FrozenPredictor.load(state["iterations"][1]["fit"]["artifact"]).metadata
    assert m1["parent_artifact"]["path"] == state["bootstrap"]["fit"]["artifact"]
    assert m2["parent_artifact"]["path"] == state["iterations"][0]["fit"]["artifact"]
    assert (m1["dataset"], m1["parent_dataset"], m2["parent_dataset"]) == (first, boot, first)
    # one agent, trained on: 3 episodes per iteration, with the predictor of each iteration
    _, ckpt = load_checkpoint(straight / "agent", "checkpoint")
    cfg = json.loads((straight / "agent" / "config.json").read_text())
    assert cfg["episodes"] == 6 and cfg["predictor"] == state["iterations"][0]["fit"]["artifact"]
    metrics = (straight / "agent" / "metrics.csv").read_text().splitlines()
    assert len(metrics) == 1 + 6
    for name in ("iterations.csv", "iterations.md", "iterations.png"):
        assert (straight / name).is_file()
    assert "iterate-holdout@v1" in json.dumps(state["iterations"][0]["holdout_metrics"])


def test_resume_after_an_interruption_gives_the_same_final_state(straight, tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "interrupted"
    real_fit, calls = fitting_module.fit_rnn, []

    def flaky_fit(cfg, *a, **kw):
        calls.append(cfg.dataset)
        if len(calls) == 3:  # the second iteration's fine-tune
            raise KeyboardInterrupt
        return real_fit(cfg, *a, **kw)

    monkeypatch.setattr(fitting_module, "fit_rnn", flaky_fit)
    code, _, err = run(capsys, "iterate", "--run-dir", str(run_dir), *ARGS)
    assert code == 130 and "interrupted" in err
    monkeypatch.setattr(fitting_module, "fit_rnn", real_fit)
    code, _, err = run(capsys, "iterate", "--run-dir", str(run_dir), *ARGS)
    assert code == 0, err
    a, _ = load_checkpoint(straight / "agent", "checkpoint")
    b, _ = load_checkpoint(run_dir / "agent", "checkpoint")
    np.testing.assert_array_equal(a["agents.theta"], b["agents.theta"])
    pa = FrozenPredictor.load(straight / "iter-2" / "predictor" / "predictor.safetensors")
    pb = FrozenPredictor.load(run_dir / "iter-2" / "predictor" / "predictor.safetensors")
    for key, value in pa.model.state_dict().items():
        np.testing.assert_array_equal(value.numpy(), pb.model.state_dict()[key].numpy(), err_msg=key)
    sa = json.loads((straight / "iterate.json").read_text())["iterations"][1]["evaluate"]
    sb = json.loads((run_dir / "iterate.json").read_text())["iterations"][1]["evaluate"]
    assert sa.pop("wall_s") >= 0 and sb.pop("wall_s") >= 0  # wall-clock time differs between runs
    # (and rounds to 0.0 for ten episodes once the kernels are compiled ahead)
    assert sa == sb


def test_a_missing_or_mismatched_starting_predictor_is_refused(tmp_path, capsys, straight):
    code, _, err = run(capsys, "iterate", "--run-dir", str(tmp_path / "a"), "--from-predictor",
                       str(tmp_path / "nope.safetensors"), *ARGS)
    assert code == 2 and "does not exist" in err
    good = straight / "bootstrap" / "predictor" / "predictor.safetensors"
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(good.read_bytes()[:-3] + b"xyz")
    (tmp_path / "bad.safetensors.sha256").write_text(Path(f"{good}.sha256").read_text())  # good's hash
    code, _, err = run(capsys, "iterate", "--run-dir", str(tmp_path / "b"), "--from-predictor", str(bad),
                       *ARGS)
    assert code == 2 and "sha256" in err
    code, _, err = run(capsys, "iterate", "--run-dir", str(straight), "--replay-fraction", "0.5", *ARGS)
    assert code == 2 and "replay_fraction" in err


def test_the_output_names_the_store_and_every_version_published(straight):
    from safelane.training.iterate import IterateOptions, render

    state = json.loads((straight / "iterate.json").read_text())
    text = render(state, IterateOptions(run_dir=straight))
    store = DatasetStore(straight / "store")
    published = [f"{name}@v{v}" for name in store.names() for v in store.versions(name)]
    line = text.splitlines()[-1]
    assert line.startswith(f"store: {straight / 'store'} (published ") and all(v in line for v in published)
    png = straight / "iterations.png"
    assert png.is_file() and png.with_suffix(".pdf").is_file()
