"""reproduce end to end on a tiny scale, its resumption, and train-agent --safety both's checks."""

import json

import numpy as np
import pytest

from safelane import cli
from safelane.predictor.artifact import save_artifact
from safelane.predictor.config import PredictorConfig
from safelane.predictor.model import StatePredictor
from safelane.predictor.normalizer import Normalizer


def run(capsys, *args):
    code = cli.main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.slow
def test_tiny_reproduce_runs_end_to_end_and_resumes(tmp_path, capsys):
    out = tmp_path / "repro"
    args = ("reproduce", "--episodes", "4", "--collect-episodes", "20", "--eval-episodes", "10",
            "--variants", "lagrangian", "--out", str(out), "--no-progress")
    code, stdout, err = run(capsys, *args)
    assert code == 0, err
    for name in ("report.md", "fig4_learning_curves.png", "fig5_collisions.png", "claims.json",
                 "predictor/predictor.safetensors", "eval/evaluation.csv", "eval/pareto.png",
                 "eval/pareto.md"):
        assert (out / name).is_file(), name
    stages = json.loads((out / "stages.json").read_text())
    assert list(stages["done"]) == ["handcrafted", "collect", "fit", "none", "both", "lagrangian", "evaluate",
                                    "report"]
    claims = json.loads((out / "claims.json").read_text())
    families = [p["family"] for p in claims["pareto"]["points"]]
    assert sorted(set(families)) == ["both", "handcrafted", "lagrangian", "none", "rule"]
    assert set(claims["pareto"]["causes"]["rule"]) >= {"all", "responsible", "cut_in"}
    assert "Safety vs speed" in (out / "report.md").read_text()
    assert stages["done"]["collect"]["dataset"] == "rollouts@v1"
    assert f"store: {out}/store (published rollouts@v1; see it with: safelane datasets list --store " \
           f"{out}/store)" in stdout
    claims_aggregate = {a["policy"]: a for a in claims["aggregate"]}
    assert set(claims_aggregate) == {"none", "handcrafted", "both", "rule"}
    assert claims_aggregate["rule"]["seeds"] is None and "iqm" in claims_aggregate["none"]
    assert (out / "fig5_collisions.pdf").is_file()
    report = (out / "report.md").read_text()
    assert "rollouts@v1" in report and "both vs handcrafted" in report
    both_cfg = json.loads((out / "agents" / "both" / "config.json").read_text())
    assert both_cfg["predictor_sha256"] == stages["done"]["fit"]["sha256"]
    metrics = (out / "agents" / "both" / "metrics.csv").read_text().splitlines()[0]
    assert "violations_dynamic" in metrics

    before = (out / "report.md").read_bytes()
    code, stdout, err = run(capsys, *args)
    assert code == 0, err
    assert stdout.count("done before, skipped") == 8
    assert (out / "report.md").read_bytes() == before


@pytest.mark.slow
def test_two_runs_with_the_same_seeds_write_the_same_report_byte_for_byte(tmp_path, capsys):
    files = ("report.md", "claims.json", "fig4_learning_curves.png", "fig5_collisions.png")
    reports = []
    for name in ("first", "second"):
        out = tmp_path / name
        code, _, err = run(capsys, "reproduce", "--seeds", "2", "--episodes", "4", "--collect-episodes", "20",
                           "--eval-episodes", "10", "--out", str(out), "--no-progress")
        assert code == 0, err
        reports.append({f: (out / f).read_bytes() for f in files})
    assert reports[0] == reports[1]
    claims = json.loads(reports[0]["claims.json"])
    assert claims["seeds"] == [0, 1] and len(claims["primary"]) == 2
    assert all(c["words"] in ("fewer", "more", "tie", "undecided") for c in claims["primary"])
    assert all(c["holm_words"] in ("fewer", "more", "tie", "undecided") for c in claims["primary"])


def test_reproduce_refuses_another_scale_in_the_same_directory(tmp_path, capsys):
    (tmp_path / "stages.json").write_text(json.dumps({"scale": {"episodes": 1}, "done": {}}))
    code, _, err = run(capsys, "reproduce", "--out", str(tmp_path), "--no-progress")
    assert code == 2 and "other settings" in err


def artifact(path, dt_s):
    states = np.random.default_rng(0).standard_normal((32, 10, 20)).astype(np.float32)
    model = StatePredictor(PredictorConfig(hidden=4), Normalizer.fit(states, states[:, :5]), dt_s=dt_s)
    return save_artifact(path, model, {"dataset": "x@v1"})


@pytest.mark.parametrize("extra, message", [
    ((), "needs predictor"),
    (("--predictor", "missing.safetensors"), "does not exist"),
    (("--predictor", "{dt}"), "dt_s is 0.5 in the artifact but the environment needs 1.0"),
    (("--predictor", "{good}", "--predictor-sha256", "0" * 64), "not the predictor_sha256 asked for"),
])
def test_train_agent_both_needs_a_matching_predictor(tmp_path, capsys, extra, message):
    bad = artifact(tmp_path / "p.safetensors", dt_s=0.5)
    good = artifact(tmp_path / "g.safetensors", dt_s=1.0)
    named = {"{dt}": str(bad), "{good}": str(good)}
    extra = tuple(named.get(e) or (str(tmp_path / e) if e.endswith(".safetensors") else e) for e in extra)
    code, _, err = run(capsys, "train-agent", "--safety", "both", *extra, "--episodes", "1",
                       "--run-dir", str(tmp_path / "run"), "--no-progress")
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run" / "checkpoint.json").exists()


@pytest.mark.slow
def test_reproduce_on_ray_writes_the_claims_and_tables_of_the_inline_run(tmp_path, capsys, ray_runtime):
    """Ray trains each (variant, seed) apart; inline trains a variant's seeds in one lockstep run."""
    files = ("report.md", "claims.json", "eval/evaluation.csv", "eval/rows.json", "predictor/report.json")
    outputs = {}
    for backend in ("inline", "ray"):
        out = tmp_path / backend
        code, stdout, err = run(capsys, "reproduce", "--seeds", "2", "--episodes", "4", "--collect-episodes",
                                "20", "--eval-episodes", "10", "--out", str(out), "--no-progress",
                                "--backend", backend, "--workers", "2")
        assert code == 0, err
        outputs[backend] = {f: (out / f).read_bytes() for f in files}
        report = json.loads(outputs[backend].pop("predictor/report.json"))
        assert report.pop("predictor") == str(out / "predictor" / "predictor.safetensors")
        outputs[backend]["predictor report"] = report
        stages = json.loads((out / "stages.json").read_text())
        assert list(stages["done"]) == ["handcrafted", "collect", "fit", "none", "both", "evaluate", "report"]
    assert outputs["ray"] == outputs["inline"]
    for variant in ("none", "handcrafted", "both"):  # on Ray every (variant, seed) was its own task
        assert (tmp_path / "inline" / "agents" / variant / "config.json").is_file()
        for seed in (0, 1):
            run_dir = tmp_path / "ray" / "agents" / variant / f"seed{seed}"
            config = json.loads((run_dir / "config.json").read_text())
            assert config["seed"] == seed and config["num_seeds"] == 1
