"""fit-rnn and predictor-report through the CLI: artifacts, reports, bad input, interrupted fits."""

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from safelane import cli
from safelane.core.errors import ConfigError
from safelane.datasets.store import DatasetStore
from safelane.predictor.artifact import FrozenPredictor
from safelane.training.runtime.configs import FitConfig
from safelane.training.stages.fitting import fit_rnn

from ..conftest import publish, run_cli

ROOT = Path(__file__).resolve().parents[2]
REPORT_FILES = ("report.json", "report.md", "error_vs_horizon.png", "pr_curve.png", "feature_errors.png")


@pytest.fixture
def store_dir(rollout_store):
    """roll@v1 and other@v1 (the session's store: tests only read it)."""
    return rollout_store


def run_cli_process(*args):
    """``python cli.py ARGS`` in a fresh process (what a user sees on stderr)."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *map(str, args)], capture_output=True,
                          text=True, timeout=300)


def run(capsys, *args):
    try:
        code = cli.main(list(args))
    except SystemExit as exc:  # refused by the argument parser
        code = exc.code
    out = capsys.readouterr()

    return code, out.out, out.err


def test_fast_dev_run_writes_nothing_and_keeps_a_trained_artifact(store_dir, point_fit, tmp_path, capsys):
    import shutil

    run_dir = tmp_path / "p"
    code, out, err = run(capsys, "fit-rnn", "--dataset", "roll@v1", "--hidden", "8", "--run-dir",
                         str(run_dir), "--fast-dev-run", "--store", str(store_dir))
    assert code == 0, err
    assert "nothing was written" in out and not run_dir.exists()
    shutil.copytree(Path(point_fit.artifact).parent, run_dir)   # the same fit (hidden 8, one epoch)
    before = (run_dir / "predictor.safetensors").read_bytes()
    code, _, err = run(capsys, "fit-rnn", "--dataset", "roll@v1", "--hidden", "8", "--run-dir", str(run_dir),
                       "--fast-dev-run", "--store", str(store_dir))
    assert code == 0, err
    assert (run_dir / "predictor.safetensors").read_bytes() == before
    code, _, err = run(capsys, "fit-rnn", "--dataset", "roll@v1", "--hidden", "8", "--run-dir", str(run_dir),
                       "--max-epochs", "1", "--store", str(store_dir))
    assert code == 2 and "--replace" in err and len(err.strip().splitlines()) == 1
    code, _, err = run(capsys, "fit-rnn", "--dataset", "roll@v1", "--hidden", "8", "--run-dir", str(run_dir),
                       "--max-epochs", "1", "--store", str(store_dir), "--replace", "--seed", "3")
    assert code == 0, err
    assert (run_dir / "predictor.safetensors").read_bytes() != before


def test_short_fit_through_the_cli_writes_artifact_and_report(store_dir, tmp_path, capsys):
    run_dir = tmp_path / "p"
    code, out, err = run(capsys, "fit-rnn", "--dataset", "roll@v1", "--cell", "lstm", "--hidden", "8",
                         "--run-dir", str(run_dir), "--max-epochs", "1", "--store", str(store_dir), "--json")

    assert code == 0, err
    summary = json.loads(out)
    assert summary["dataset"] == "roll@v1" and summary["windows"]["train"] > 0
    for name in (*REPORT_FILES, "config.json", "predictor.safetensors", "predictor.safetensors.sha256"):
        assert (run_dir / name).is_file(), name
    frozen = FrozenPredictor.load(run_dir / "predictor.safetensors",
                                  expect={"history": 10, "horizon": 5, "dt_s": 1.0})
    meta = frozen.metadata
    assert meta["cell"] == "lstm" and meta["dataset"] == "roll@v1"
    assert len(meta["dataset_manifest_sha256"]) == 64 and "model_ade_m" in meta["metrics"]
    report = json.loads((run_dir / "report.json").read_text())
    assert set(report["methods"]) == {"model", "persistence", "constant_velocity", "idm"}
    assert len(report["winners"]["gap_displacement"]) == 5

    code, out, err = run(capsys, "predictor-report", "--predictor", str(run_dir / "predictor.safetensors"),
                         "--dataset", "other", "--store", str(store_dir), "--out", str(tmp_path / "r"))
    assert code == 0, err
    assert "constant_velocity" in out and "lineage:" in out
    assert all((tmp_path / "r" / n).is_file() for n in REPORT_FILES)
    other = json.loads((tmp_path / "r" / "report.json").read_text())
    assert other["dataset"] == "other@v1" and other["split"] == "all"


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_the_oracle_row_on_a_recollection_scores_the_same_test_windows(store_dir, tmp_path, capsys):
    store = DatasetStore(tmp_path / "store")
    publish(store, "roll", 24, seed=0)
    publish(store, "roll-oracle", 24, seed=0, oracle_samples=4)  # the same transitions, and the oracle
    run_dir = tmp_path / "p"
    fit = fit_rnn(FitConfig("roll", hidden=8, max_epochs=1), store, run_dir, progress=False)
    assert "oracle_auprc_within_k" not in fit.summary
    code, out, err = run(capsys, "predictor-report", "--predictor", str(run_dir / "predictor.safetensors"),
                         "--dataset", "roll-oracle", "--store", str(store.root), "--out", str(tmp_path / "r"))
    assert code == 0, err
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["split"].startswith("test (the transitions of roll@v1")
    assert report["windows"] == fit.windows["test"]
    assert report["summary"]["model_ade_m"] == pytest.approx(fit.summary["model_ade_m"], rel=1e-9)
    assert report["oracle"]["samples"] == 4 and "reliability.png" in out
    assert (tmp_path / "r" / "reliability.png").is_file() and "## The limit" in out


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_short_fit_keeps_the_best_checkpoint_and_fine_tunes(store_dir, tmp_path, capsys):
    first = tmp_path / "a"
    summary = fit_rnn(FitConfig("roll", hidden=8, max_epochs=2, batch_size=256), DatasetStore(store_dir),
                      first, progress=False)
    assert (first / "checkpoints" / "best.ckpt").is_file() and summary.epochs == 2
    assert list((first / "logs").glob("version_*/metrics.csv"))
    again = fit_rnn(FitConfig("roll", hidden=8, max_epochs=2, batch_size=256), DatasetStore(store_dir),
                    tmp_path / "b", progress=False)
    assert summary.summary == again.summary  # seeded and deterministic: the same data, the same model
    code, _, err = run(capsys, "fit-rnn", "--dataset", "other", "--run-dir", str(tmp_path / "c"),
                       "--init-from", str(first / "predictor.safetensors"), "--max-epochs", "1",
                       "--store", str(store_dir), "--no-progress")
    assert code == 0, err
    child = FrozenPredictor.load(tmp_path / "c" / "predictor.safetensors").metadata
    assert child["hidden"] == 8 and child["parent_artifact"]["path"] == str(first / "predictor.safetensors")
    code, _, err = run(capsys, "fit-rnn", "--dataset", "other", "--run-dir", str(tmp_path / "d"),
                       "--init-from", str(first / "predictor.safetensors"), "--hidden", "16",
                       "--store", str(store_dir))
    assert code == 2 and "hidden 8" in err


def test_an_interrupted_fit_leaves_the_previous_artifact(store_dir, point_fit, tmp_path, monkeypatch):
    import shutil

    run_dir = tmp_path / "p"
    shutil.copytree(Path(point_fit.artifact).parent, run_dir)   # a finished fit (seed 0)
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    import safelane.core.fileio

    real = safelane.core.fileio.replace_atomically

    def half_written(path, write):
        if Path(path).name == "predictor.safetensors":
            Path(path).with_name(".predictor.safetensors.99999999-x.tmp").write_bytes(b"partial")
            raise KeyboardInterrupt
        real(path, write)

    monkeypatch.setattr("safelane.training.stages.fitting.replace_atomically", half_written)
    with pytest.raises(KeyboardInterrupt):
        fit_rnn(FitConfig("roll", hidden=8, max_epochs=1, seed=1), DatasetStore(store_dir), run_dir,
                progress=False, replace=True)
    monkeypatch.setattr("safelane.training.stages.fitting.replace_atomically", real)

    # every file of the previous fit as it was (its report too), and nothing of the new one's stage left
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()} == before
    assert not [p for p in run_dir.iterdir() if ".tmp" in p.name or p.name.startswith(".commit-")]
    loaded = FrozenPredictor.load(run_dir / "predictor.safetensors")
    assert loaded.metadata["fit"]["seed"] == 0


@pytest.mark.parametrize("args, message", [
    (("--dataset", "nope@v1"), "nope"),
    (("--dataset", "roll@v7"), "v7"),
    (("--dataset", "roll", "--history", "190", "--horizon", "20"), "long enough"),
    (("--dataset", "../../etc"), "name"),
])
def test_bad_datasets_are_one_line_errors(store_dir, tmp_path, capsys, args, message):
    code, out, err = run(capsys, "fit-rnn", *args, "--run-dir", str(tmp_path / "x"), "--fast-dev-run",
                         "--store", str(store_dir))
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x" / "predictor.safetensors").exists()


def test_nan_in_the_data_is_refused(tmp_path, capsys):
    store = DatasetStore(tmp_path / "s")

    def poison(columns):
        columns["state"] = np.array(columns["state"], copy=True)
        columns["state"][7, 3] = np.nan

    publish(store, "bad", 4, seed=0, mutate=poison)
    code, _, err = run(capsys, "fit-rnn", "--dataset", "bad", "--run-dir", str(tmp_path / "x"),
                       "--fast-dev-run", "--store", str(tmp_path / "s"))
    assert code == 2 and "NaN" in err and "row 7" in err
    # a real process: Lightning's banner (configured when it is first imported) must stay quiet too
    r = run_cli_process("fit-rnn", "--dataset", "bad", "--run-dir", tmp_path / "x", "--store", tmp_path / "s")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "NaN" in r.stderr, r.stderr


def test_a_pickle_given_as_init_from_is_refused_without_running(store_dir, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "model.ckpt"
    evil.write_bytes(pickle.dumps(_Payload(str(marker))))
    args = ["fit-rnn", "--dataset", "roll", "--run-dir", str(tmp_path / "x"), "--init-from", str(evil),
            "--store", str(store_dir)]
    r = run_cli(*args)
    assert r.returncode == 2 and "not a frozen predictor" in r.stderr and not marker.exists()


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_fit_that_diverges_writes_no_artifact(store_dir, tmp_path, monkeypatch):
    from safelane.predictor.lightning import PredictorModule

    real = PredictorModule.losses
    monkeypatch.setattr(PredictorModule, "losses",
                        lambda self, *batch: {k: v * float("nan") for k, v in real(self, *batch).items()})
    with pytest.raises(ConfigError, match="diverged"):
        fit_rnn(FitConfig("roll", hidden=8, max_epochs=2), DatasetStore(store_dir), tmp_path / "p",
                progress=False)
    assert not (tmp_path / "p" / "predictor.safetensors").exists()
    assert not (tmp_path / "p" / "report.json").exists()


@pytest.mark.parametrize("lr", ["1e38", "2", "inf", "nan", "0"])
def test_learning_rates_outside_0_1_are_refused(store_dir, tmp_path, capsys, lr):
    code, _, err = run(capsys, "fit-rnn", "--dataset", "roll", "--run-dir", str(tmp_path / "p"), "--lr", lr,
                       "--store", str(store_dir))
    assert code == 2 and ("lr must be" in err or "--lr" in err) and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "p").exists()


def test_replay_mix_keeps_new_windows_and_a_seeded_share_of_old_ones():
    from safelane.datasets.windows import SequenceWindows
    from safelane.training.stages.fitting import replay_mix

    episodes = np.repeat(np.arange(10), 20)                       # 10 episodes of 20 steps
    states = np.zeros((len(episodes), 20), np.float32)
    windows = SequenceWindows.build(episodes, states, states, np.zeros(len(episodes), np.int64), 2, 2)
    split = (np.arange(len(windows)), np.arange(0), np.arange(len(windows))[:5])
    mixed = replay_mix(windows, split, new_from=8, fraction=0.25, seed=3)
    part = mixed[0]
    episode = windows.window_episode[part]
    new_total = int((windows.window_episode >= 8).sum())
    assert (episode >= 8).sum() == new_total                     # every new window is kept
    assert (episode < 8).sum() == round(new_total * 0.25 / 0.75)  # old ones are a quarter of the mix
    assert np.all(np.diff(part) > 0)                              # sorted, no repeats
    assert np.array_equal(mixed[0], replay_mix(windows, split, 8, 0.25, seed=3)[0])
    assert not np.array_equal(mixed[0], replay_mix(windows, split, 8, 0.25, seed=4)[0])
    assert len(mixed[1]) == 0 and len(mixed[2]) == 0              # no new windows there: none kept


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_a_multi_modal_fit_reports_its_trajectories(store_dir, tmp_path, capsys):
    run_dir = tmp_path / "m"
    code, out, err = run(capsys, "fit-rnn", "--dataset", "roll@v1", "--hidden", "8", "--modes", "3",
                         "--run-dir", str(run_dir), "--max-epochs", "1", "--store", str(store_dir), "--json")
    assert code == 0, err
    summary = json.loads(out)["summary"]
    assert summary["modes"] == 3 and summary["model_min_ade_k_m"] > 0
    report = json.loads((run_dir / "report.json").read_text())
    # the most probable trajectory is one of the K
    assert report["modes"]["min_fde_m"] <= report["model_trajectory"]["min_fde_m"] + 1e-9
    assert len(report["modes"]["nll_per_step"]) == 5 and "## K = 3 trajectories" in \
        (run_dir / "report.md").read_text()
    code, _, err = run(capsys, "fit-rnn", "--dataset", "roll@v1", "--modes", "2", "--init-from",
                       str(run_dir / "predictor.safetensors"), "--run-dir", str(tmp_path / "n"),
                       "--max-epochs", "1", "--store", str(store_dir))
    assert code == 2 and "modes" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("dataset", ["roll", "roll@v1"])
def test_a_fit_resolves_its_version_once_and_reads_its_manifest_once(store_dir, tmp_path, monkeypatch,
                                                                    dataset):
    """Each listing and each manifest read is a remote call on S3: ``fit-rnn`` makes one of each."""
    from safelane.training.runtime.configs import FitConfig
    from safelane.training.stages.fitting import fit_rnn

    calls = {"versions": 0, "manifest": 0}
    real_versions, real_read = DatasetStore.versions, DatasetStore._read_manifest

    def versions(self, name):
        calls["versions"] += 1
        return real_versions(self, name)

    def read_manifest(self, ident):   # every manifest read goes through here
        calls["manifest"] += 1
        return real_read(self, ident)

    monkeypatch.setattr(DatasetStore, "versions", versions)
    monkeypatch.setattr(DatasetStore, "_read_manifest", read_manifest)
    fit_rnn(FitConfig(dataset=dataset, hidden=8, fast_dev_run=True), DatasetStore(store_dir), tmp_path / "p",
            progress=False)
    assert calls == {"versions": 1, "manifest": 1}


def test_the_loss_figure_names_the_loss_the_fit_sums():
    from safelane.training.reports.plots import TD_LOSS_NAMES
    from safelane.training.runtime.configs import FitConfig
    from safelane.training.stages.fitting import fit_loss_label

    assert fit_loss_label(FitConfig(dataset="d")) == "smooth L1 of normalized residuals"
    assert fit_loss_label(FitConfig(dataset="d", risk_head=True)).endswith("+ risk BCE")
    assert "3 trajectories" in fit_loss_label(FitConfig(dataset="d", modes=3))
    assert TD_LOSS_NAMES["mse"] == "squared TD error"


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_oracle_columns_for_another_horizon_are_named_not_dropped_silently(tmp_path, capsys):
    store = DatasetStore(tmp_path / "store")
    publish(store, "roll-oracle", 24, seed=0, oracle_samples=2)         # oracle columns for k = 5
    code, out, err = run(capsys, "fit-rnn", "--dataset", "roll-oracle", "--store", str(store.root),
                         "--hidden", "8", "--max-epochs", "1", "--horizon", "3",
                         "--run-dir", str(tmp_path / "p"))
    assert code == 0, err
    note = ("no oracle row: the version's oracle columns are for a horizon of 5 steps, these windows "
            "predict 3 (fit with --horizon 5, or collect with --oracle-horizon 3)")
    assert f"  note: {note}" in out.splitlines()
    report = json.loads((tmp_path / "p" / "report.json").read_text())
    assert "oracle" not in report and report["oracle_note"] == note
    assert f"Oracle: {note}." in (tmp_path / "p" / "report.md").read_text()


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_the_versions_datasets_split_made_serve_as_the_fit_s_splits(tmp_path, capsys):
    store = DatasetStore(tmp_path / "store")
    publish(store, "roll", 30, seed=0)
    publish(store, "other", 6, seed=500)
    root = str(store.root)
    code, out, err = run(capsys, "datasets", "split", "roll", "--fractions", "0.6,0.2,0.2", "--store", root)
    assert code == 0, err
    fit = ("fit-rnn", "--dataset", "roll-train", "--hidden", "8", "--max-epochs", "1", "--store", root)
    code, out, err = run(capsys, *fit, "--val-dataset", "roll-val", "--test-dataset", "roll-test",
                         "--run-dir", str(tmp_path / "p"), "--json")
    assert code == 0, err
    summary = json.loads(out)
    from safelane.predictor.data import load_windows

    sizes = {part: len(load_windows(store, f"roll-{part}", 10, 5).windows)
             for part in ("train", "val", "test")}
    assert summary["windows"] == sizes                 # every window of each version, nothing re-split
    report = json.loads((tmp_path / "p" / "report.json").read_text())
    assert report["split"] == "all of roll-test@v1 (the test version)" and report["windows"] == sizes["test"]
    meta = FrozenPredictor.load(tmp_path / "p" / "predictor.safetensors").metadata
    assert meta["split_datasets"] == {"train": "roll-train@v1", "val": "roll-val@v1", "test": "roll-test@v1"}
    assert "split_seed" not in meta
    # a later report knows what the artifact has seen: all of train and val, none of test
    artifact = str(tmp_path / "p" / "predictor.safetensors")
    code, out, err = run(capsys, "predictor-report", "--predictor", artifact, "--dataset", "roll-test",
                         "--store", root, "--out", str(tmp_path / "r"), "--json")
    assert code == 0, err
    assert json.loads(out)["training_overlap"]["seen_episodes"] == 0
    code, out, err = run(capsys, "predictor-report", "--predictor", artifact, "--dataset", "roll-val",
                         "--store", root, "--out", str(tmp_path / "r2"))
    assert code == 2 and "--include-seen" in err
    # splits that are not one source's: refused in one line, nothing written
    for val, test, message in (("roll", "roll-test", "are in both roll-train@v1 and roll@v1"),
                               ("other", "roll-test", "share no ancestor"),
                               ("roll-val", None, "go together")):
        args = [*fit, "--val-dataset", val, *(["--test-dataset", test] if test else []),
                "--run-dir", str(tmp_path / "bad")]
        code, out, err = run(capsys, *args)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "bad" / "predictor.safetensors").exists()
