"""Crash-point matrix: kill each command at each named point, rerun it, compare with an unbroken run.

A run "recovers" when the rerun (the same command, or ``--resume`` for train-agent) exits 0 and its
outputs equal those of an uninterrupted run: metrics, evaluations and final networks of training,
the data of a dataset version (and no extra version where a stage publishes), the tensors of a
predictor, and the stage records of ``iterate`` and ``reproduce`` less their wall-clock fields (float
metrics to rounding, see ``conftest.METRIC_REL_TOL``; datasets, counts, evaluations and networks
exactly).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from .conftest import (
    assert_same_records,
    built_once,
    checkpoint_arrays,
    cli,
    csv_rows,
    killed,
    read_json,
    without_timing,
)

pytestmark = pytest.mark.slow

TRAIN = ["train-agent", "--safety", "handcrafted", "--episodes", "6", "--eval-every", "2",
         "--eval-episodes", "2", "--checkpoint-every", "300", "--no-progress"]


def assert_same_run(a: Path, b: Path) -> None:
    assert csv_rows(a / "metrics.csv") == csv_rows(b / "metrics.csv")
    assert csv_rows(a / "evals.csv") == csv_rows(b / "evals.csv")
    xa, xb = checkpoint_arrays(a), checkpoint_arrays(b)
    assert xa.keys() == xb.keys()
    for k in xa:
        np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)


def run_to_the_end(args: list, flag: str, path: Path) -> None:
    """Run ``args FLAG PATH`` uninterrupted, asserting it succeeds."""
    r = cli(*args, flag, path, timeout=900)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def whole_run(tmp_path_factory) -> Path:
    shared = built_once(tmp_path_factory, "train", lambda d: run_to_the_end(TRAIN, "--run-dir", d / "whole"))
    return shared / "whole"


@pytest.mark.parametrize("point", ["train:step:3", "before-replace:config.json",
                                   "before-replace:checkpoint.json:1", "after-replace:checkpoint.json:1",
                                   "before-replace:metrics.csv:2", "train:step:700",
                                   "before-replace:checkpoint-2.safetensors"])
@pytest.mark.parametrize("rerun", ["--resume", "plain"])
def test_train_agent_recovers(whole_run, tmp_path, point, rerun):
    run = tmp_path / "run"
    assert killed(cli(*TRAIN, "--run-dir", run, crash=point))
    has_checkpoint = (run / "checkpoint.json").exists()
    r = cli(*TRAIN, "--run-dir", run, *([rerun] if rerun == "--resume" else []))
    if rerun == "plain" and has_checkpoint:  # a checkpointed run is continued only when asked to
        assert r.returncode == 2 and "--resume" in r.stderr
        r = cli(*TRAIN, "--run-dir", run, "--resume")
    assert r.returncode == 0, r.stderr
    assert_same_run(whole_run, run)
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]


SHORT = [*TRAIN[:4], "3", *TRAIN[5:]]


def extend_once(d: Path) -> None:
    """A 3-episode run (``short``) and a copy of it extended to 6 episodes (``whole``)."""
    run_to_the_end(SHORT, "--run-dir", d / "short")
    shutil.copytree(d / "short", d / "whole")
    run_to_the_end([*TRAIN, "--resume"], "--run-dir", d / "whole")


@pytest.fixture(scope="module")
def extension(tmp_path_factory) -> Path:
    return built_once(tmp_path_factory, "extension", extend_once)


@pytest.mark.parametrize("point", ["train:step:3", "before-replace:config.json",
                                   "before-replace:checkpoint.json:1", "train:step:400"])
def test_killed_extension_keeps_every_evaluation(extension, tmp_path, point):
    run = tmp_path / "run"
    shutil.copytree(extension / "short", run)
    assert killed(cli(*TRAIN, "--run-dir", run, "--resume", crash=point))
    r = cli(*TRAIN, "--run-dir", run, "--resume")
    assert r.returncode == 0, r.stderr
    assert_same_run(extension / "whole", run)
    assert [int(e["episode"]) for e in csv_rows(run / "evals.csv")] == [0, 2, 3, 4, 6]


COLLECT = ["collect", "--policy", "rule", "--episodes", "8", "--num-envs", "4", "--dataset", "d",
           "--no-progress"]


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    """The store of an uninterrupted ``collect``."""
    return built_once(tmp_path_factory, "collect", lambda d: run_to_the_end(COLLECT, "--store", d / "ref")
                      ) / "ref"


@pytest.mark.parametrize("point", ["collect:recorded", "store:file-written", "store:before-manifest",
                                   "store:after-manifest"])
def test_collect_leaves_no_half_version(collected, tmp_path, point):
    store = tmp_path / "store"
    assert killed(cli(*COLLECT, "--store", store, crash=point))
    listed = cli("datasets", "list", "--store", store)
    assert listed.returncode == 0, listed.stderr
    published = point == "store:after-manifest"
    assert ("d@v1" in listed.stdout) == published
    r = cli(*COLLECT, "--store", store)
    assert r.returncode == 0, r.stderr
    newest = r.stdout.strip()
    # killed after its create, the publish is found again by its intent, not published twice
    assert newest == "d@v1" and cli("datasets", "list", "--store", store).stdout.count("d@v") == 1
    assert (store / "d" / "README-v1.md").is_file()       # the card a kill after the create left unwritten
    if published:   # the dead publisher's intent, which recorded the commit, is dropped once found
        assert not list((store / "d" / "publishing").glob("*.json"))
    assert cli("datasets", "validate", newest, "--store", store).returncode == 0
    from safelane.datasets.store import DatasetStore

    a, b = DatasetStore(collected).manifest("d@v1"), DatasetStore(store).manifest(newest)
    assert [f.sha256 for f in a.files] == [f.sha256 for f in b.files]
    assert not list((store / "d" / "tmp").iterdir()) or point != "store:after-manifest"


def fit_args(store: Path) -> list:
    return ["fit-rnn", "--dataset", "d", "--store", store, "--history", "4", "--horizon", "2",
            "--max-epochs", "2", "--hidden", "16", "--no-progress"]


def fit_once(base: Path) -> None:
    """A store of 30 rule episodes under ``base``, an uninterrupted fit on it, and one of another seed."""
    run_to_the_end([*COLLECT[:4], "30", *COLLECT[5:]], "--store", base / "store")
    run_to_the_end(fit_args(base / "store"), "--run-dir", base / "whole")
    run_to_the_end([*fit_args(base / "store"), "--seed", "5"], "--run-dir", base / "earlier")


@pytest.fixture(scope="module")
def fit_inputs(tmp_path_factory):
    base = built_once(tmp_path_factory, "fit", fit_once)
    return fit_args(base / "store"), base / "whole" / "predictor.safetensors", base / "earlier"


def tensors(path: Path) -> dict:
    from safelane.predictor.artifact import FrozenPredictor

    return {k: v.numpy() for k, v in FrozenPredictor.load(path).model.state_dict().items()}


def fit_seed(path: Path) -> int:
    from safelane.predictor.artifact import FrozenPredictor

    return FrozenPredictor.load(path).metadata["fit"]["seed"]


def assert_same_weights(got: dict, want: dict) -> None:
    """Weights of one fit: equal up to float rounding (one CI run saw a fit differ from its twin)."""
    assert got.keys() == want.keys()
    for k in want:
        worst = float(np.max(np.abs(got[k] - want[k]))) if got[k].size else 0.0
        assert np.allclose(got[k], want[k], rtol=1e-4, atol=1e-6), f"{k}: max |diff| {worst:.3g}"


SIDECAR = "predictor.safetensors.sha256"


# A fit's files are staged, then committed (core.commits): the points before the record (the staged
# writes), the record itself, and each rename after it (the two-digest sidecar, the artifact, the sidecar
# naming the new digest only).
@pytest.mark.parametrize("point", ["fit:trained", "before-replace:report.json", "before-replace:config.json",
                                   "before-replace:predictor.safetensors", "after-replace:COMMIT.json",
                                   "commit:report.json", f"commit:{SIDECAR}:1",
                                   "commit:predictor.safetensors", f"commit:{SIDECAR}:2"])
@pytest.mark.parametrize("existing", [False, True])
def test_fit_rnn_always_leaves_a_loadable_artifact(fit_inputs, tmp_path, point, existing):
    fit, reference, earlier = fit_inputs
    run = tmp_path / "run"
    if existing:  # an earlier fit (of other settings), the same for every case, is being replaced
        shutil.copytree(earlier, run, symlinks=True)
        old = tensors(run / "predictor.safetensors")
    assert killed(cli(*fit, "--run-dir", run, "--replace", crash=point))
    artifact = run / "predictor.safetensors"
    if existing or artifact.exists():  # old or new loads, never neither
        seed = fit_seed(artifact)
        assert seed in ((5, 0) if existing else (0,))
        assert_same_weights(tensors(artifact), old if seed == 5 else tensors(reference))
    r = cli(*fit, "--run-dir", run, "--replace")
    assert r.returncode == 0, r.stderr
    assert_same_weights(tensors(artifact), tensors(reference))
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]


ITERATE = ["iterate", "--iterations", "2", "--episodes-per-iteration", "3", "--collect-episodes", "12",
           "--fit-epochs", "1", "--eval-episodes", "5", "--no-progress"]


def relative_paths(obj, root: Path, name: str):
    """``obj`` with ``root`` in its strings replaced by ``name`` (two runs live in two directories)."""
    return json.loads(json.dumps(obj).replace(str(root), name))


def iterate_outputs(run: Path):
    state = without_timing(read_json(run / "iterate.json"))
    agent = run / "agent"
    return relative_paths(state, run, "RUN"), csv_rows(agent / "evals.csv"), checkpoint_arrays(agent)


def kill_then_rerun(args: list, flag: str, path: Path, point: str | None) -> Path:
    """Run ``args FLAG PATH`` (killed at ``point`` first, if given) to the end; returns PATH."""
    if point is not None:
        assert killed(cli(*args, flag, path, crash=point, timeout=900))
    run_to_the_end(args, flag, path)
    return path


@pytest.fixture(scope="module")
def whole_loop(tmp_path_factory):
    shared = built_once(tmp_path_factory, "iterate",
                        lambda d: run_to_the_end(ITERATE, "--run-dir", d / "loop"))
    return iterate_outputs(shared / "loop")


@pytest.mark.parametrize("point", ["train:step:3", "stage:agent", "store:after-manifest:1", "stage:fit",
                                   "train:step:700", "stage:train:2", "store:after-manifest:3",
                                   "stage:evaluate:2"])
def test_iterate_recovers(whole_loop, tmp_path, point):
    run = kill_then_rerun(ITERATE, "--run-dir", tmp_path / "loop", point)
    state, evals, arrays = iterate_outputs(run)
    assert_same_records(state, whole_loop[0])
    assert evals == whole_loop[1]
    for k in arrays:
        np.testing.assert_array_equal(arrays[k], whole_loop[2][k], err_msg=k)
    from safelane.datasets.store import DatasetStore

    assert DatasetStore(run / "store").versions("iterate") == [1, 2, 3]  # published once each


REPRODUCE = ["reproduce", "--episodes", "3", "--collect-episodes", "12", "--eval-episodes", "10",
             "--seeds", "1", "--no-progress"]


def reproduce_outputs(out: Path):
    stages = without_timing(read_json(out / "stages.json"))
    return relative_paths(stages, out, "OUT"), checkpoint_arrays(out / "agents" / "both")


@pytest.fixture(scope="module")
def whole_reproduction(tmp_path_factory):
    shared = built_once(tmp_path_factory, "reproduce",
                        lambda d: run_to_the_end(REPRODUCE, "--out", d / "out"))
    return reproduce_outputs(shared / "out")


@pytest.mark.parametrize("point", ["train:step:3", "store:after-manifest", "stage:collect", "stage:fit",
                                   "train:step:1200"])
def test_reproduce_recovers(whole_reproduction, tmp_path, point):
    out = kill_then_rerun(REPRODUCE, "--out", tmp_path / "out", point)
    stages, arrays = reproduce_outputs(out)
    assert_same_records(stages, whole_reproduction[0])
    for k in arrays:
        np.testing.assert_array_equal(arrays[k], whole_reproduction[1][k], err_msg=k)

    from safelane.datasets.store import DatasetStore

    assert DatasetStore(out / "store").versions("rollouts") == [1]
    shutil.rmtree(out)
