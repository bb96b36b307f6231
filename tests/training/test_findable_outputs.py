"""Where things are and what the CLI says: missing stores, lineage guard, --resume, --json, --version."""

import json

import pytest
import yaml

from ..conftest import run_cli

TRAIN = ("--episodes", "2", "--eval-every", "2", "--eval-episodes", "1", "--ddqn.learning-starts", "50")


@pytest.mark.parametrize("action", [("list",), ("show", "d"), ("validate", "d"), ("diff", "d@v1", "d@v2")])
def test_a_missing_store_is_an_error_not_an_empty_listing(tmp_path, action):
    r = run_cli("datasets", *action, "--store", tmp_path / "nowhere")
    assert r.returncode == 2 and "no dataset store at" in r.stderr and r.stdout == ""
    assert not (tmp_path / "nowhere").exists()


def test_another_policy_into_a_dataset_needs_parent_or_new_lineage(tmp_path):
    store = ("--store", tmp_path / "s")
    run = tmp_path / "agent"
    assert run_cli("train-agent", *TRAIN, "--run-dir", run).returncode == 0
    assert run_cli("collect", "--policy", "rule", "--episodes", "2", "--dataset", "d", *store).returncode == 0
    assert run_cli("collect", "--policy", "rule", "--episodes", "2", "--dataset", "d", "--seed", "5",
                   *store).stdout.strip() == "d@v2"                       # the same policy may add versions
    r = run_cli("collect", "--agent", run, "--episodes", "2", "--dataset", "d", *store)
    assert r.returncode == 2 and "holds rollouts of rule" in r.stderr and "--parent d@v2" in r.stderr
    assert run_cli("datasets", "list", *store).stdout.count("\n") == 2     # nothing was published
    r = run_cli("collect", "--agent", run, "--episodes", "2", "--dataset", "d", "--parent", "d@v2", *store)
    assert r.stdout.strip() == "d@v3", r.stderr
    r = run_cli("collect", "--policy", "rule", "--episodes", "2", "--dataset", "d", "--new-lineage", *store)
    assert r.stdout.strip() == "d@v4", r.stderr


def test_resume_replays_the_run_s_options_and_json_numbers_are_numbers(tmp_path):
    run = tmp_path / "run"
    r = run_cli("train-agent", *TRAIN, "--num-seeds", "2", "--run-dir", run, "--json")
    first = json.loads(r.stdout)
    assert isinstance(first["env_steps_per_s"], float) and isinstance(first["episodes_done"][0], int)
    assert all(isinstance(v, float) for row in first["final_eval"] for k, v in row.items()
               if k in ("mean_return", "collision_rate", "mean_speed_mps"))
    r = run_cli("train-agent", "--run-dir", run, "--resume", "--episodes", "4", "--json")
    assert r.returncode == 0, r.stderr
    done = json.loads(r.stdout)
    assert done["episodes_done"] == [4, 4]                                  # --num-seeds 2 came from the run
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["num_seeds"] == 2 and saved["eval_every"] == 2 and saved["episodes"] == 4


@pytest.mark.parametrize("action", [("list",), ("show", "d"), ("validate", "d"), ("diff", "d@v1", "d@v2")])
def test_datasets_actions_print_json(tmp_path, action):
    store = ("--store", tmp_path / "s")
    for seed in ("0", "1"):
        run_cli("collect", "--policy", "rule", "--episodes", "2", "--dataset", "d", "--seed", seed, *store)
    r = run_cli("datasets", *action, *store, "--json")
    assert r.returncode == 0, r.stderr
    assert isinstance(json.loads(r.stdout), dict)


def test_version_and_help():
    r = run_cli("--version")
    assert r.returncode == 0 and r.stdout.startswith("safelane ")
    assert "95 %" in run_cli("simulate", "--help").stdout or "95%" in run_cli("simulate", "--help").stdout
    assert "%%" not in run_cli("simulate", "--help").stdout
    assert "export-mcap" in run_cli("datasets", "--help").stdout
