"""train-agent and evaluate end to end: run directories, resume equivalence and bad input."""

import csv
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from safelane.core.errors import ConfigError
from safelane.rl.agent.config import DDQNConfig
from safelane.training.runtime.agent_runs import load_agents
from safelane.training.runtime.checkpoint import CheckpointError, load_checkpoint
from safelane.training.runtime.configs import EvaluateConfig, TrainAgentConfig
from safelane.training.stages.agent import train_agent
from safelane.training.stages.evaluation import evaluate

from ..conftest import default_sigint
from ..conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[2]
SMALL = DDQNConfig(learning_starts=100, buffer_size=5000, collision_buffer_size=1000,
                   epsilon_decay_steps=2000, target_sync_every=100)


def small_cfg(**kw):
    base = {"safety": "handcrafted", "episodes": 4, "eval_every": 2, "eval_episodes": 2,
            "checkpoint_every_steps": 150, "ddqn": SMALL}
    return TrainAgentConfig(**(base | kw))


def rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def theta(run_dir):
    meta = json.loads((run_dir / "checkpoint.json").read_text())
    return load_file(str(run_dir / meta["arrays"]))["agents.theta"]


def test_train_and_evaluate_through_the_cli(tmp_path):
    run = tmp_path / "hc"
    r = cli("train-agent", "--safety", "handcrafted", "--episodes", "3", "--run-dir", str(run),
            "--eval-every", "2", "--eval-episodes", "2", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["episodes_done"] == [3]
    for name in ("config.json", "metrics.csv", "evals.csv", "learning_curve.png", "checkpoint.json"):
        assert (run / name).exists(), name
    metrics = rows(run / "metrics.csv")
    assert [int(m["episode"]) for m in metrics] == [1, 2, 3]
    assert {"total_reward", "length", "collision", "overrides_handcrafted", "violations_handcrafted",
            "epsilon", "mean_loss"} <= set(metrics[0])
    assert [int(e["episode"]) for e in rows(run / "evals.csv")] == [0, 2, 3]

    r = cli("evaluate", "--agent", str(run), "--episodes", "10", "--traffic", "5,25", "--json",
            "--num-envs", "5")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert [(x["traffic"], x["episodes"], x["shield"]) for x in report] == [(5, 5, True), (25, 5, True)]
    assert {"collision_rate", "collision_ci95", "mean_speed_mps", "overrides_per_episode",
            "lane_changes_per_episode"} <= set(report[0])
    for name in ("evaluation.csv", "evaluation.md", "collisions.png"):
        assert (run / "eval" / name).exists()
    assert "runtime shield" in (run / "eval" / "evaluation.md").read_text()
    table = rows(run / "eval" / "evaluation.csv")   # intervals as numeric _lo / _hi columns
    assert "collision_ci95" not in table[0] and len(table) == 2
    for row, got in zip(table, report, strict=True):
        for name in ("collision_ci95", "mean_speed_ci95", "mean_return_ci95", "responsible_ci95"):
            assert [float(row[f"{name}_lo"]), float(row[f"{name}_hi"])] == got[name]

    r = cli("evaluate", "--policy", "rule", "--episodes", "4", "--traffic", "10,20",
            "--out", str(tmp_path / "rule"))
    assert r.returncode == 0, r.stderr
    assert "| rule | 10 |" in r.stdout


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_resume_extension_equals_one_long_run(tmp_path):
    long_run = train_agent(small_cfg(episodes=6), tmp_path / "long", progress=False)
    train_agent(small_cfg(episodes=3), tmp_path / "split", progress=False)
    split = train_agent(small_cfg(episodes=6), tmp_path / "split", resume=True, progress=False)
    assert split.episodes_done == long_run.episodes_done == [6]
    np.testing.assert_array_equal(theta(tmp_path / "long"), theta(tmp_path / "split"))
    a, b = rows(tmp_path / "long" / "metrics.csv"), rows(tmp_path / "split" / "metrics.csv")
    assert a == b


def test_interrupted_run_resumes_to_the_same_result(tmp_path):
    train_agent(small_cfg(), tmp_path / "whole", progress=False)
    train_agent(small_cfg(), tmp_path / "cut", progress=False, max_steps=333)   # "killed" mid-episode
    train_agent(small_cfg(), tmp_path / "cut", resume=True, progress=False)
    np.testing.assert_array_equal(theta(tmp_path / "whole"), theta(tmp_path / "cut"))
    assert rows(tmp_path / "whole" / "metrics.csv") == rows(tmp_path / "cut" / "metrics.csv")


def test_batched_seeds_run_and_evaluate(tmp_path):
    summary = train_agent(small_cfg(num_seeds=2, episodes=2), tmp_path / "two", progress=False)
    assert summary.episodes_done == [2, 2]
    policies = load_agents(tmp_path / "two")
    assert [p.name for p in policies] == ["handcrafted/seed0", "handcrafted/seed1"]
    out = evaluate(policies, EvaluateConfig(episodes=2, traffic=(10,), num_envs=2), progress=False)
    assert len(out) == 2


def snapshot(directory):
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "done"
    train_agent(small_cfg(episodes=2), run, progress=False)
    return run


def test_existing_run_dir_is_not_overwritten(finished_run):
    before = snapshot(finished_run)
    with pytest.raises(ConfigError, match="already exists"):
        train_agent(small_cfg(episodes=2), finished_run, progress=False)
    assert snapshot(finished_run) == before


def test_resume_with_different_config_is_refused(finished_run):
    before = snapshot(finished_run)
    with pytest.raises(ConfigError, match="ddqn.lr"):
        train_agent(small_cfg(episodes=2, ddqn=replace(SMALL, lr=5e-4)), finished_run, resume=True,
                    progress=False)
    with pytest.raises(ConfigError, match="safety"):
        train_agent(small_cfg(episodes=2, safety="none"), finished_run, resume=True, progress=False)
    assert snapshot(finished_run) == before


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_tampered_or_truncated_checkpoint_is_refused(finished_run, tmp_path, damage):
    run = tmp_path / "copy"
    run.mkdir()
    for name, data in snapshot(finished_run).items():
        (run / name).write_bytes(data)
    arrays = run / json.loads((run / "checkpoint.json").read_text())["arrays"]
    data = bytearray(arrays.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0xFF
    else:
        data = data[: len(data) // 3]
    arrays.write_bytes(bytes(data))
    before = snapshot(run)
    with pytest.raises(CheckpointError, match="sha256"):
        train_agent(small_cfg(episodes=4), run, resume=True, progress=False)
    with pytest.raises(CheckpointError):
        load_agents(run)
    assert snapshot(run) == before


def test_checkpoint_with_wrong_shapes_is_refused(finished_run, tmp_path):
    run = tmp_path / "shapes"
    run.mkdir()
    for name, data in snapshot(finished_run).items():
        (run / name).write_bytes(data)
    cfg = json.loads((run / "config.json").read_text())
    cfg["num_seeds"] = 3
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="wrong shapes"):
        load_agents(run)
    with pytest.raises(ConfigError):
        train_agent(small_cfg(episodes=4, num_seeds=3), run, resume=True, progress=False)


@pytest.mark.parametrize("args", [
    ("train-agent", "--safety", "bogus", "--run-dir", "x"),
    ("train-agent", "--episodes", "0", "--run-dir", "x"),
    ("train-agent", "--episodes", "-5", "--run-dir", "x"),
    ("train-agent", "--safety", "both", "--episodes", "2", "--run-dir", "RUN"),
    ("train-agent", "--resume", "--run-dir", "RUN"),
    ("evaluate", "--agent", "RUN"),
    ("evaluate", "--policy", "rule", "--episodes", "2", "--traffic", "5,10,15"),
])
def test_bad_input_is_one_line(tmp_path, args):
    args = tuple(str(tmp_path / "missing") if a == "RUN" else a for a in args)
    r = cli(*args)
    assert r.returncode == 2, r.stdout
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "missing").exists()


@pytest.mark.slow  # a real subprocess SIGKILLed mid-run (the fault suite kills at every named point too)
def test_sigkill_mid_run_then_resume_matches_uninterrupted(tmp_path):
    import os
    import signal
    import time

    args = ["train-agent", "--safety", "handcrafted", "--episodes", "12", "--eval-every", "4",
            "--eval-episodes", "2", "--checkpoint-every", "200", "--no-progress"]
    assert cli(*args, "--run-dir", str(tmp_path / "whole")).returncode == 0
    victim = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, str(ROOT / "cli.py"), *args, "--run-dir", str(victim)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline:
        meta = victim / "checkpoint.json"
        if meta.exists() and json.loads(meta.read_text())["state"]["saves"] >= 3:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = json.loads((victim / "checkpoint.json").read_text())["state"]["steps"]
    r = cli(*args, "--run-dir", str(victim), "--resume")
    assert r.returncode == 0, r.stderr
    assert killed_at < sum(int(m["length"]) for m in rows(victim / "metrics.csv"))
    np.testing.assert_array_equal(theta(tmp_path / "whole"), theta(victim))
    assert rows(tmp_path / "whole" / "metrics.csv") == rows(victim / "metrics.csv")
    assert len(list(victim.glob("checkpoint-*.safetensors"))) == 1


def test_checkpoint_write_leaves_one_file_and_cleans_stale_temporaries(tmp_path):
    from safelane.training.runtime.checkpoint import load_checkpoint, save_checkpoint

    (tmp_path / ".ck-7.safetensors.tmp").write_bytes(b"half-written")
    for k in (1, 2):
        save_checkpoint(tmp_path, "ck", {"x": np.arange(3) * k}, {"k": k}, k)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck-2.safetensors", "ck.json"]
    arrays, state = load_checkpoint(tmp_path, "ck")
    assert state == {"k": 2} and arrays["x"].tolist() == [0, 2, 4]


def test_a_run_that_never_checkpointed_starts_over_with_or_without_resume(tmp_path):
    whole = tmp_path / "whole"
    train_agent(small_cfg(episodes=2), whole, progress=False)
    for flag in (False, True):
        run = tmp_path / f"killed-{flag}"
        train_agent(small_cfg(episodes=2), run, progress=False, max_steps=5)
        for p in run.glob("checkpoint*"):  # as if killed before its first checkpoint
            p.unlink()
        train_agent(small_cfg(episodes=2), run, resume=flag, progress=False)
        assert rows(run / "metrics.csv") == rows(whole / "metrics.csv")
        np.testing.assert_array_equal(theta(run), theta(whole))


def test_resume_of_a_directory_that_does_not_exist_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        train_agent(small_cfg(episodes=2), tmp_path / "typo", resume=True, progress=False)
    assert not (tmp_path / "typo").exists()


def test_a_directory_with_other_files_is_not_taken_over(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="holds other files"):
        train_agent(small_cfg(episodes=2), tmp_path, progress=False)


def test_nested_options_reach_the_run_and_its_saved_config_replays_it(tmp_path):
    args = ["train-agent", "--safety", "handcrafted", "--episodes", "3", "--eval-every", "2",
            "--eval-episodes", "2", "--ddqn.lr", "5e-4", "--highway.traffic.aggressive-share", "0.3",
            "--no-progress"]
    assert cli(*args, "--run-dir", tmp_path / "a").returncode == 0
    recorded = json.loads((tmp_path / "a" / "config.json").read_text())
    assert recorded["ddqn"]["lr"] == 5e-4 and recorded["highway"]["traffic"]["aggressive_share"] == 0.3
    r = cli("train-agent", "--config", tmp_path / "a" / "config.yaml", "--run-dir", tmp_path / "b",
            "--no-progress")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "b" / "config.json").read_text()) == recorded
    for name in ("metrics.csv", "evals.csv"):
        assert rows(tmp_path / "a" / name) == rows(tmp_path / "b" / name)
    np.testing.assert_array_equal(theta(tmp_path / "a"), theta(tmp_path / "b"))


def test_a_seed_trained_alone_learns_what_it_learns_beside_other_seeds(tmp_path):
    """What lets reproduce --backend ray train each seed as its own task with the inline claims."""
    from tests.conftest import run_cli

    base = ("train-agent", "--episodes", "12", "--safety", "handcrafted", "--no-progress")
    assert run_cli(*base, "--num-seeds", "2", "--run-dir", tmp_path / "both").returncode == 0
    assert run_cli(*base, "--seed", "1", "--run-dir", tmp_path / "alone").returncode == 0

    def rows(run, seed):
        with open(tmp_path / run / "metrics.csv") as fh:
            return [{k: v for k, v in r.items() if k != "agent"} for r in csv.DictReader(fh)
                    if r["seed"] == seed]

    alone, beside = rows("alone", "1"), rows("both", "1")
    assert len(alone) == 12 and alone == beside
    assert any(r["mean_loss"] != "nan" for r in alone)  # learning had started
    def theta(run):
        return load_file(str(next((tmp_path / run).glob("checkpoint-*.safetensors"))))["agents.theta"]

    assert theta("alone")[0].tobytes() == theta("both")[1].tobytes()


def test_load_agent_predicts_as_sb3_models_do(finished_run):
    import safelane
    from safelane.rl.agent.qnet import q_values

    agent = safelane.load_agent(finished_run)
    obs = np.random.default_rng(0).uniform(-1, 1, (5, 20)).astype(np.float32)
    actions, state = agent.predict(obs, deterministic=True)
    assert state is None and actions.shape == (5,)
    theta = load_checkpoint(finished_run, "checkpoint")[0]["agents.theta"][:1]
    np.testing.assert_array_equal(actions, q_values(theta, obs[None])[0].argmax(axis=1))
    single, _ = agent.predict(obs[2])
    assert isinstance(single, int) and single == actions[2]
    assert agent.shielded and repr(agent) == "Agent('handcrafted/seed0', shielded=True)"
    assert safelane.load_agent(finished_run, name="handcrafted/seed0").name == agent.name
    with pytest.raises(ConfigError, match=r"observation must be \(20,\) or \(n, 20\), got shape \(19,\)"):
        agent.predict(obs[0, :19])
    with pytest.raises(ConfigError, match="has no agent 'none/seed0'; it has handcrafted/seed0"):
        safelane.load_agent(finished_run, name="none/seed0")


def _interrupt(args, ready, timeout_s=120.0):
    """Start ``safelane train-agent args``, wait until ``ready()`` holds, send Ctrl-C; its result."""
    import signal
    import time

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, str(root / "cli.py"), "train-agent", *args, "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=root,
                            preexec_fn=default_sigint)
    deadline = time.monotonic() + timeout_s
    while not ready() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)  # into the training loop
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, err


TINY = ("--episodes", "3000", "--eval-every", "3000", "--eval-episodes", "2", "--safety", "handcrafted")


def test_ctrl_c_before_the_first_checkpoint_says_nothing_was_saved(tmp_path):
    run = tmp_path / "run"
    code, err = _interrupt(["--run-dir", str(run), *TINY], lambda: (run / "config.yaml").exists())
    assert code == 130, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("safelane train-agent: interrupted; nothing was saved: stopped at lockstep step ")
    assert "before the first checkpoint (step 20,000, --checkpoint-every-steps)" in line
    assert not (run / "checkpoint.json").exists()


def test_ctrl_c_after_a_checkpoint_says_where_it_resumes(tmp_path):
    import shlex

    run = tmp_path / "my run"
    args = ["--run-dir", str(run), *TINY, "--checkpoint-every-steps", "400"]
    code, err = _interrupt(args, lambda: (run / "checkpoint.json").exists())
    assert code == 130, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("safelane train-agent: interrupted; kept the checkpoint of lockstep step ")
    step = int(line.split("lockstep step ")[1].split(" ")[0].replace(",", ""))
    assert step > 0 and step % 400 == 0
    assert json.loads((run / "checkpoint.json").read_text())["state"]["steps"] == step
    resume = line.split("resume with: ")[1]
    assert resume == f"safelane train-agent --run-dir {shlex.quote(str(run))} --resume"
    # the command as printed continues the run: interrupted again, it has kept a later checkpoint
    again = shlex.split(resume)[2:]
    code, err = _interrupt(again, lambda: json.loads((run / "checkpoint.json").read_text())["state"]["steps"]
                           > step)
    assert code == 130 and "kept the checkpoint of lockstep step" in err, err
    later = int(err.strip().splitlines()[-1].split("lockstep step ")[1].split(" ")[0].replace(",", ""))
    assert later > step
