"""Predictive shields through the commands: shield-report, evaluate --shield, simulate and record with a
shield, the oracle signal and the training shield (resumable), a user's source, and bad input."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from safelane.core.errors import ConfigError
from safelane.training.runtime.configs import TrainAgentConfig
from safelane.training.stages.agent import train_agent

from ..conftest import run_cli
from .test_train_agent import SMALL, rows, small_cfg, theta

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    """Two handcrafted agents trained for 3 episodes."""
    run = tmp_path_factory.mktemp("agents") / "hc"
    train_agent(small_cfg(num_seeds=2, episodes=3), run, progress=False)
    return run


@pytest.fixture(scope="module")
def risk_artifact(rollout_store, tmp_path_factory):
    """A GRU of 8 with a risk head, fitted for one epoch on the session's rollouts."""
    from safelane.datasets.store import DatasetStore
    from safelane.training.runtime.configs import FitConfig
    from safelane.training.stages.fitting import fit_rnn

    out = tmp_path_factory.mktemp("risk-fit")
    fit_rnn(FitConfig("roll", hidden=8, max_epochs=1, risk_head=True), DatasetStore(rollout_store), out,
            progress=False)
    return out / "predictor.safetensors"


def test_the_shield_report_pairs_every_source_and_threshold_with_the_base(agents, risk_artifact, tmp_path,
                                                                           monkeypatch):
    monkeypatch.chdir(ROOT)   # examples.risk imports from the working directory
    out = tmp_path / "report"
    sources = ["persistence", "cv", f"risk:{risk_artifact}", "oracle:2", "examples.risk:Headway"]
    r = run_cli("shield-report", "--agent", agents, "--source", *sources, "--threshold", "0.3", "0.6",
                "--episodes", "10", "--num-envs", "2", "--out", out, "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    lines = report["shields"]
    assert report["agents"] == 2 and report["base"] == "handcrafted" and len(lines) == 2 * len(sources)
    assert {ln["shield"] for ln in lines} == {f"handcrafted+{s}@{t}" for s in sources
                                              for t in ("0.3", "0.6")}
    for ln in lines:   # AUPRC is undefined (NaN) for an agent whose visited states had no violation
        auprc = ln["open_loop"]["auprc"]["mean"]
        assert auprc is None or 0 <= auprc <= 1
        assert ln["differences"]["collision_rate"]["seeds"] == 2
    oracle = [ln for ln in lines if ln["source"] == "oracle:2"]
    assert all(ln["oracle_share"] in (None, 1.0) for ln in oracle)
    for name in ("shields.md", "shields.json", "curve.png", "fronts.png", "evaluation.md", "config.yaml"):
        assert (out / name).is_file(), name
    # every shield drove the same episodes: each (agent, shield, density) row has the same count
    table = (out / "evaluation.csv").read_text().splitlines()[1:]
    assert len(table) == 2 * (1 + 2 * len(sources)) * 5
    assert len({line.split(",")[3] for line in table}) == 1
    assert_rerenders_byte_for_byte(out, tmp_path / "again")


@pytest.fixture(scope="module")
def per_action_artifact(tmp_path_factory):
    """A GRU of 8 with a per-action head, one epoch on rule rollouts labelled by oracle:2."""
    from safelane.datasets.store import DatasetStore
    from safelane.training.runtime.configs import CollectConfig, FitConfig
    from safelane.training.stages.collection import collect
    from safelane.training.stages.fitting import fit_rnn

    root = tmp_path_factory.mktemp("per-action")
    store = DatasetStore(root / "store")
    collect(CollectConfig("cf", episodes=12, policy="rule", num_envs=4, counterfactual="oracle:2"), store,
            progress=False)
    fit_rnn(FitConfig("cf", hidden=8, max_epochs=1, per_action_risk=True, risk_precision=0.05), store,
            root / "fit", progress=False)
    return root / "fit" / "predictor.safetensors"


def test_a_labelled_report_scores_every_candidate_and_writes_the_foresight(agents, per_action_artifact,
                                                                            tmp_path):
    from safelane.predictor.artifact import FrozenPredictor

    out = tmp_path / "report"
    pa = f"risk:{per_action_artifact}"
    recorded = FrozenPredictor.load(per_action_artifact).metadata["per_action"]["threshold_record"]
    sources = ["cv", pa, "oracle:2"] + ([f"{pa}@recorded"] if recorded["threshold"] is not None else [])
    r = run_cli("shield-report", "--agent", agents, "--source", *sources, "--threshold", "0.3",
                "--labeller", "oracle:2", "--labelled-every", "3", "--episodes", "10", "--num-envs", "2",
                "--out", out, "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    lines = {ln["shield"]: ln for ln in json.loads(r.stdout)["shields"]}
    for spec in ("cv", pa, "oracle:2"):
        ol = lines[f"handcrafted+{spec}@0.3"]["open_loop"]
        assert {"auprc", "cf_auprc", "regret"} <= set(ol), spec
        assert all(v >= -1e-12 for v in ol["regret"]["a"])  # no shield beats the labeller's own choice
    if recorded["threshold"] is not None:
        assert lines[f"handcrafted+{pa}@recorded"]["threshold"] == pytest.approx(recorded["threshold"])
    foresight = json.loads((out / "foresight.json").read_text())
    assert foresight["oracle"] == "handcrafted+oracle:2@0.3" and foresight["labeller"] == "oracle:2"
    assert {"auprc", "cf_auprc", "regret"} <= set(foresight["correlations"])
    assert "share of the oracle's gain" in (out / "foresight.md").read_text()
    assert_rerenders_byte_for_byte(out, tmp_path / "again")


def assert_rerenders_byte_for_byte(report: Path, again: Path) -> None:
    """The report written again from its rows (evaluation.csv, the open-loop scores) is the same bytes."""
    from safelane.training.reports.shields import rerender

    rerender(report, again)
    written = sorted(p.name for p in again.iterdir())
    assert {"shields.md", "shields.json", "fronts.png"} <= set(written)
    for name in written:
        assert (again / name).read_bytes() == (report / name).read_bytes(), name


def test_evaluate_compares_named_shields_paired_by_agent(agents, tmp_path):
    out = tmp_path / "eval"
    r = run_cli("evaluate", "--agent", agents, "--shield", "handcrafted", "--shield", "handcrafted+cv@0.3",
                "--shield", "none", "--episodes", "5", "--out", out, "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    names = {row["policy"] for row in json.loads(r.stdout)}
    shields = ("handcrafted", "handcrafted+cv@0.3", "none")
    assert names == {f"handcrafted/seed{i} [{s}]" for i in (0, 1) for s in shields}
    report = json.loads((out / "shields.json").read_text())
    assert report["base"] == "handcrafted" and {ln["shield"] for ln in report["shields"]} == {
        "handcrafted+cv@0.3", "none"}
    assert (out / "shields.md").is_file() and (out / "fronts.png").is_file()
    assert report["threshold_provenance"] == "pre-specified"
    assert "**pre-specified** (stated before this run)" in (out / "shields.md").read_text()
    assert_rerenders_byte_for_byte(out, tmp_path / "again")


def test_a_shield_reports_intervals_are_recomputed_from_its_json_alone(agents, tmp_path):
    """shields.json keeps every comparison's per-agent values: recompute() gives the printed interval."""
    from safelane.training.reports.seed_stats import recompute

    out = tmp_path / "eval"
    r = run_cli("evaluate", "--agent", agents, "--shield", "handcrafted", "--shield", "none",
                "--shield", "handcrafted+cv@0.3", "--episodes", "10", "--out", out, "--no-progress",
                "--post-hoc")
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "shields.json").read_text())
    assert report["threshold_provenance"] == "post-hoc" and "conditional on the evaluation episodes" in \
        report["intervals"]["conditioning"]
    markdown = (out / "shields.md").read_text()
    assert "**post-hoc**" in markdown and "no verdict here is confirmatory" in markdown
    for line in report["shields"]:
        assert line["agents"] == ["handcrafted/seed0", "handcrafted/seed1"]
        assert line["family"] == "confirmatory"
        assert line["provenance"] == ("post-hoc" if line["threshold"] is not None else "pre-specified")
        for endpoint, stored in line["differences"].items():
            again = recompute(stored)
            assert again.verdict == stored["verdict"] and len(stored["a"]) == 2, endpoint
            if stored["verdict"] != "undecided":
                assert list(again.ci95) == pytest.approx(stored["ci95"], rel=1e-12), endpoint
            assert line["holm_verdicts"][endpoint] in ("tie", "undecided", stored["verdict"])


def test_two_runs_of_one_variant_are_four_agents_not_two(agents, tmp_path):
    """Agents were named VARIANT/seedN, so two runs' seed 0 were averaged as one "seed"."""
    import shutil

    twin = tmp_path / "twin"
    shutil.copytree(agents, twin)
    out = tmp_path / "eval"
    r = run_cli("evaluate", "--agent", agents, "--agent", twin, "--shield", "handcrafted", "--shield", "none",
                "--episodes", "5", "--out", out, "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    names = {row["policy"].split(" [")[0] for row in json.loads(r.stdout)}
    assert names == {f"{run}/handcrafted/seed{i}" for run in (agents, twin) for i in (0, 1)}
    report = json.loads((out / "shields.json").read_text())
    assert report["agents"] == 4 and report["shields"][0]["differences"]["collision_rate"]["seeds"] == 4
    again = run_cli("evaluate", "--agent", agents, "--agent", f"{agents}/", "--episodes", "5",
                    "--out", tmp_path / "again", "--no-progress")
    assert again.returncode == 2 and "given twice" in again.stderr


def test_agents_of_one_name_twice_are_refused_by_the_report():
    from safelane.training.reports.shields import pooled_by_agent

    from .test_pareto import evaluation_row

    rows = [evaluation_row(policy="a/seed0 [none]", traffic=5) for _ in range(2)]
    with pytest.raises(ValueError, match="appears twice"):
        pooled_by_agent(rows)


def test_simulate_and_record_drive_behind_a_predictive_shield(tmp_path):
    r = run_cli("simulate", "--episodes", "4", "--num-envs", "2", "--shield", "handcrafted+oracle:2@0.3",
                "--json", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["overall"]["overrides_per_episode"] > 0
    pytest.importorskip("imageio")
    r = run_cli("record", "--policy", "rule", "--episodes", "1", "--traffic", "10", "--format", "gif",
                "--shield", "cv@0.5", "--out", tmp_path / "v")
    assert r.returncode == 0, r.stderr
    assert len(list((tmp_path / "v").glob("*.gif"))) == 1


def test_the_oracle_signal_trains_the_paper_s_mechanism_and_resumes_to_the_same_result(tmp_path):
    from safelane.rl.agent.config import LearnedSafetyConfig

    cfg = small_cfg(safety="both", episodes=2, learned=LearnedSafetyConfig(signal="oracle:2"))
    train_agent(cfg, tmp_path / "whole", progress=False)
    flagged = sum(int(r["violations_dynamic"]) for r in rows(tmp_path / "whole" / "metrics.csv"))
    assert flagged > 0
    train_agent(cfg, tmp_path / "cut", progress=False, max_steps=233)      # "killed" mid-episode
    train_agent(cfg, tmp_path / "cut", resume=True, progress=False)
    np.testing.assert_array_equal(theta(tmp_path / "whole"), theta(tmp_path / "cut"))
    assert rows(tmp_path / "whole" / "metrics.csv") == rows(tmp_path / "cut" / "metrics.csv")


def test_the_training_shield_replaces_actions_and_resumes_to_the_same_result(tmp_path):
    cfg = small_cfg(episodes=2, shield="oracle:2@0.3")
    train_agent(cfg, tmp_path / "whole", progress=False)
    overrides = sum(int(r["overrides_predictive"]) for r in rows(tmp_path / "whole" / "metrics.csv"))
    assert overrides > 0
    train_agent(cfg, tmp_path / "cut", progress=False, max_steps=233)
    train_agent(cfg, tmp_path / "cut", resume=True, progress=False)
    np.testing.assert_array_equal(theta(tmp_path / "whole"), theta(tmp_path / "cut"))
    assert rows(tmp_path / "whole" / "metrics.csv") == rows(tmp_path / "cut" / "metrics.csv")


@pytest.mark.parametrize(("kw", "message"), [
    ({"safety": "both", "learned": {"signal": "oracle:0"}}, "must be one of point, risk or oracle:N"),
    ({"safety": "both", "predictor": "p.safetensors", "learned": {"signal": "oracle:4"}},
     "needs no predictor"),
    ({"safety": "none", "shield": "cv@0.3"}, "needs a shielded variant"),
    ({"shield": "handcrafted+cv@0.3"}, "must be SOURCE@TAU"),
    ({"shield": "warp@0.3"}, "unknown risk source 'warp'"),
])
def test_bad_training_signals_and_shields_are_refused(kw, message):
    from safelane.rl.agent.config import LearnedSafetyConfig

    with pytest.raises(ConfigError, match=message):
        learned = kw.pop("learned", None)
        TrainAgentConfig(**kw, ddqn=SMALL, **({"learned": LearnedSafetyConfig(**learned)} if learned else {}))


SOURCES = '''
import numpy as np

class WrongShape:
    name, horizon, history = "wrong", 5, 1
    def risk(self, query, candidates):
        return np.zeros(3)

class Short:
    name, horizon, history = "short", 3, 1
    def risk(self, query, candidates):
        return np.zeros(candidates.shape)
'''


@pytest.mark.parametrize(("shield", "message"), [
    ("handcrafted+warp@0.3", "unknown risk source 'warp'"),
    ("handcrafted+cv@1.5", "the risk threshold must be in [0, 1], got 1.5"),
    ("handcrafted+cv@high", "the risk threshold 'high' is not a number"),
    ("rule+cv@0.3", "only the handcrafted shield stacks"),
    ("handcrafted+oracle:0@0.3", "oracle:N needs N samples"),
    ("handcrafted+risk:missing.safetensors@0.3", "missing.safetensors"),
    ("handcrafted+mysources:Short@0.3", "risk source mysources:Short looks 3 steps ahead, this run 5"),
    ("handcrafted+mysources:WrongShape@0.3", "must return probabilities in [0, 1] of shape (1, 1)"),
])
def test_bad_shields_are_refused_in_one_line(shield, message, tmp_path, monkeypatch):
    (tmp_path / "mysources.py").write_text(textwrap.dedent(SOURCES))
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    r = run_cli("simulate", "--episodes", "2", "--num-envs", "1", "--shield", shield, "--no-progress")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr


def test_a_source_without_a_risk_head_or_of_another_horizon_is_refused(point_fit, tmp_path):
    artifact = point_fit.artifact
    r = run_cli("simulate", "--episodes", "2", "--num-envs", "1", "--shield", f"risk:{artifact}@0.3",
                "--no-progress")
    assert r.returncode == 2 and "has no risk head" in r.stderr and f"margin:{artifact}" in r.stderr
    r = run_cli("simulate", "--episodes", "2", "--num-envs", "1", "--shield", f"margin:{artifact}@0.3",
                "--risk-horizon", "3", "--no-progress")
    assert r.returncode == 2 and "looks 5 steps ahead, this run 3" in r.stderr, r.stderr


def test_the_example_risk_source_shields_as_its_docstring_says(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)   # `examples` imports from the working directory, as in the docstring
    text = (ROOT / "examples" / "risk.py").read_text().replace("\\\n", " ")
    simulate, evaluate = [line.split()[1:] for line in text.splitlines()
                          if line.strip().startswith("safelane ")]
    r = run_cli(*simulate, "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["overall"]["overrides_per_episode"] > 0
    out = tmp_path / "eval"
    r = run_cli(*[str(out) if a == "runs/eval-headway" else a for a in evaluate], "--no-progress")
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "shields.json").read_text())
    assert [ln["shield"] for ln in report["shields"]] == ["handcrafted+examples.risk:Headway@0.5"]


def test_the_paper_scale_shield_report_re_renders_byte_for_byte_from_its_rows(tmp_path):
    """The 8-agent, 9-source report made by the commit before the shield room (benchmarks/RESULTS.md,
    issue 40): this code writes its text again from its evaluation.csv and open-loop scores, byte for
    byte (``benchmarks/experiments/shield_rerender.py`` compares its figures too)."""
    from safelane.training.reports.shields import rerender

    report = ROOT / "benchmarks" / "figures" / "shields_rerun"
    rerender(report, tmp_path / "again")
    for name in ("shields.md", "shields.json"):
        assert (tmp_path / "again" / name).read_bytes() == (report / name).read_bytes(), name


@pytest.mark.parametrize("edit, says", [
    (lambda t: t.replace("True", "Maybe", 1), "shield is 'Maybe', not True or False"),
    (lambda t: t.replace("mean_return,", "mr,", 1), "has no value for column 'mean_return'"),
    (lambda t: t.splitlines()[0] + "\n" + t.splitlines()[1][:40] + "\n", "has no value for column"),
])
def test_a_tampered_evaluation_csv_is_refused_in_one_line(tmp_path, edit, says):
    """The rows a re-render reads are checked: a bad cell or a missing column names the file and row."""
    import shutil

    from safelane.core.errors import SafelaneError
    from safelane.training.reports.shields import rerender

    report = tmp_path / "report"
    shutil.copytree(ROOT / "benchmarks" / "figures" / "shields_rerun", report)
    csv_file = report / "evaluation.csv"
    csv_file.write_text(edit(csv_file.read_text()))
    with pytest.raises(SafelaneError, match="evaluation.csv: row 0") as caught:
        rerender(report, tmp_path / "again")
    assert says in str(caught.value) and "\n" not in str(caught.value)
