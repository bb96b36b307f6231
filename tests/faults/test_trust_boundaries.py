"""The trust boundaries (issue 38) of user code and input: plug-ins, streamed workers, seeds, bounded input.

Each test is one numbered case of the issue, driven through the real command line in real
subprocesses: plug-ins are modules written into the test's directory and named as ``module:attribute``;
the store's cases (lost S3 replies, gc across hosts and clocks, push, a trickling server) are in
:mod:`.test_trust_boundaries_stores`. Every case failed at a9328fa (the figures of that run are in
benchmarks/RESULTS.md, "Trust boundaries (issue 38)").
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from .conftest import ROOT, assert_one_line_error, built_once, cli, read_json

pytestmark = pytest.mark.slow

COLLECT = ("collect", "--policy", "rule", "--episodes", "8", "--num-envs", "4", "--dataset", "d",
           "--no-progress")
EVAL = ("evaluate", "--shield", "handcrafted", "--episodes", "30", "--traffic", "25", "--json",
        "--no-progress")
FIT = ("--history", "4", "--horizon", "2", "--max-epochs", "1", "--hidden", "8", "--no-progress")
TRAIN = ("train-agent", "--episodes", "2", "--eval-every", "2", "--eval-episodes", "2", "--no-progress")

PLUGINS = '''
import sys
import numpy as np

class Fast:                     # always accelerates, touches nothing
    def act(self, obs, states):
        return np.ones(len(obs), dtype=np.int64)

class Blind(Fast):              # and then writes "nothing ahead" into the states it was handed
    def act(self, obs, states):
        actions = super().act(obs, states)
        states[:, 2:] = 120.0
        obs[...] = 0.0
        return actions

class Scribbler(Fast):          # writes into what it was handed after choosing
    def act(self, obs, states):
        actions = super().act(obs, states)
        states[...] = -999.0
        return actions

class Ragged(Fast):
    def act(self, obs, states):
        return [[1], [1, 2]] + [[0]] * (len(obs) - 2)

class BadArray:
    def __array__(self, dtype=None, copy=None):
        raise RuntimeError("no array for you")

class RaisesInArray(Fast):
    def act(self, obs, states):
        return BadArray()

class Exits(Fast):
    def act(self, obs, states):
        sys.exit(0)

class ExitsWithMessage(Fast):
    def act(self, obs, states):
        sys.exit("bye")

class Chatty(Fast):
    def act(self, obs, states):
        print("hello from the policy")
        return super().act(obs, states)

class Risk:                     # a low risk everywhere: the shield lets every action through
    name, horizon, history = "r", 5, 1
    def risk(self, query, candidates):
        return np.full(np.shape(candidates), 0.1)

class RiskScribbler(Risk):      # and writes into its candidates and the query
    def risk(self, query, candidates):
        out = super().risk(query, candidates)
        candidates[...] = 0
        query.states[...] = 0.0
        return out

class Strings:
    metadata = {"history": 2, "horizon": 2}
    def predict(self, states, actions):
        return np.full((len(states), 2, 20), "x")

class Huge:
    metadata = {"history": 10**8, "horizon": 2}
    def predict(self, states, actions):
        return np.zeros((len(states), 2, 20))

class WrongShape:
    metadata = {"history": 2, "horizon": 2}
    def predict(self, states, actions):
        return np.zeros((len(states), 3, 20))

class Module:                   # a safety module that flags nothing
    name, penalty = "mine", 0.0
    def pre_action(self, states, actions):
        return None
    def post_action(self, states, actions, next_states, collisions):
        return None
    def episode_start(self, mask):
        pass
    def arrays(self):
        return {}
    def load(self, arrays):
        pass

class WritingModule(Module):
    def post_action(self, states, actions, next_states, collisions):
        actions[...] = 0
        next_states[...] = 0.0
        states[...] = 0.0
        return None
'''


@pytest.fixture
def plugins(tmp_path) -> Path:
    """A working directory holding ``plugs.py`` (the plug-ins), ``broken.py`` and ``raises.py``."""
    (tmp_path / "plugs.py").write_text(textwrap.dedent(PLUGINS))
    (tmp_path / "broken.py").write_text("def act(:\n")
    (tmp_path / "raises.py").write_text("raise RuntimeError('at import')\n")
    (tmp_path / "exits.py").write_text("import sys\nsys.exit(0)\n")
    return tmp_path


def evaluate(where: Path, policy: str, *extra: str) -> list[dict]:
    r = cli(*EVAL, "--policy", policy, "--out", where / f"eval-{policy.replace(':', '-')}", *extra, cwd=where)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def without_names(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "policy"} for row in rows]


# --- 1. plug-ins write into what they are handed ---------------------------------------------------

def test_a_policy_that_writes_into_its_states_does_not_blind_the_shield(plugins):
    assert without_names(evaluate(plugins, "plugs:Blind")) == without_names(evaluate(plugins, "plugs:Fast"))


def test_a_policy_that_writes_into_its_states_does_not_change_the_record(plugins):
    store = plugins / "store"
    r = cli("collect", "--policy", "plugs:Scribbler", "--episodes", "4", "--num-envs", "2", "--dataset", "s",
            "--store", store, "--no-progress", cwd=plugins)
    assert r.returncode == 0, r.stderr
    assert cli("datasets", "validate", "s@v1", "--store", store).returncode == 0
    from safelane.datasets.store import DatasetStore

    table = DatasetStore(store).read_table("s@v1").to_pandas()
    import numpy as np

    state = np.stack(table["state"].to_numpy())
    nxt = np.stack(table["next_state"].to_numpy())
    same_episode = table["episode_id"].to_numpy()[1:] == table["episode_id"].to_numpy()[:-1]
    assert not (state == -999.0).any()
    assert (state[1:][same_episode] == nxt[:-1][same_episode]).all()


def test_a_risk_source_that_writes_into_its_candidates_does_not_change_the_executed_action(plugins):
    clean = evaluate(plugins, "rule", "--shield", "plugs:Risk@0.5")
    scribbled = evaluate(plugins, "rule", "--shield", "plugs:RiskScribbler@0.5")
    assert without_names(clean) == without_names(scribbled)


def test_a_safety_module_that_writes_into_actions_does_not_change_training(plugins):
    runs = {}
    for module in ("Module", "WritingModule"):
        run = plugins / f"run-{module}"
        r = cli(*TRAIN, "--safety", "handcrafted", "--safety-module", f"plugs:{module}", "--run-dir", run,
                cwd=plugins)
        assert r.returncode == 0, r.stderr
        runs[module] = [{k: v for k, v in row.items() if k not in ("wall_s", "env_steps_per_s")}
                        for row in _csv(run / "metrics.csv")]
    assert runs["Module"] == runs["WritingModule"]


def _csv(path: Path) -> list[dict]:
    import csv

    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# --- 2. the streamed dataset under DataLoader workers ------------------------------------------------

def test_streamed_windows_are_yielded_once_across_dataloader_workers(tmp_path):
    r = cli(*COLLECT, "--store", tmp_path / "store")
    assert r.returncode == 0, r.stderr
    code = textwrap.dedent(f"""
        import json, sys
        from torch.utils.data import DataLoader
        from safelane.predictor.torch_data import StreamingWindowDataset
        ds = StreamingWindowDataset("d@v1", history=4, horizon=2, store={str(tmp_path / 'store')!r},
                                    batch_size=64, shuffle=False)
        counts = {{}}
        for workers in (0, 2):
            seen = 0
            for states, actions, targets in DataLoader(ds, batch_size=None, num_workers=workers):
                seen += len(states)
            counts[workers] = seen
        print(json.dumps({{"windows": ds.stream.count(ds.episodes), **counts}}))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    assert counts["0"] == counts["2"] == counts["windows"]


# --- 4. seeds beyond 64 bits --------------------------------------------------------------------------

def test_seeds_that_overflow_int64_are_refused_before_any_work(tmp_path):
    r = cli("collect", "--policy", "rule", "--seed", str(2**63 - 1), "--episodes", "8", "--dataset", "d",
            "--store", tmp_path / "store", "--no-progress")
    assert "seed" in assert_one_line_error(r)
    assert not (tmp_path / "store").exists()


# --- 5. an interrupted fit-rnn --replace --------------------------------------------------------------

@pytest.fixture(scope="module")
def fitted(tmp_path_factory) -> Path:
    """A store with d@v1 and a finished fit of it (seed 0), made once."""
    def build(w: Path) -> None:
        for args in ((*COLLECT, "--store", w / "store"),
                     ("fit-rnn", "--dataset", "d@v1", "--store", w / "store", "--run-dir", w / "fit", *FIT)):
            r = cli(*args)
            assert r.returncode == 0, (args, r.stderr)
    return built_once(tmp_path_factory, "trust-fitted", build)


def fit_is_consistent(run: Path) -> int:
    """The seed of the fit whose files ``run`` holds, after checking that all of them describe it."""
    from safelane.predictor.artifact import FrozenPredictor

    meta = FrozenPredictor.load(run / "predictor.safetensors").metadata      # settles a pending commit
    report, config = read_json(run / "report.json"), read_json(run / "config.json")
    assert config["fit"]["seed"] == meta["fit"]["seed"]
    assert report["summary"]["model_ade_m"] == meta["metrics"]["model_ade_m"]     # the same fit's scores
    assert not [p for p in run.iterdir() if p.name.startswith(".commit-")]
    figures = sorted(p.stem for p in run.glob("*.png"))
    assert "loss" in figures and figures == sorted(p.stem for p in run.glob("*.pdf"))   # each as PNG and PDF
    assert (run / "config.yaml").is_file()
    return meta["fit"]["seed"]


@pytest.mark.parametrize("point, new", [("before-replace:config.json", False),
                                        ("before-replace:predictor.safetensors", False),
                                        ("commit:report.md", True), ("commit:predictor.safetensors", True)])
def test_a_replace_killed_anywhere_leaves_one_fit(fitted, tmp_path, point, new):
    world = tmp_path / "w"
    shutil.copytree(fitted, world)
    args = ("fit-rnn", "--dataset", "d@v1", "--store", world / "store", "--run-dir", world / "fit", *FIT,
            "--seed", "7", "--replace")
    r = cli(*args, crash=point)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert fit_is_consistent(world / "fit") == (7 if new else 0)


def test_a_replace_interrupted_by_sigint_leaves_the_old_fit(fitted, tmp_path):
    from .test_store_seams import start_stopped

    world = tmp_path / "w"
    shutil.copytree(fitted, world)
    proc = start_stopped("fit-rnn", "--dataset", "d@v1", "--store", world / "store", "--run-dir",
                         world / "fit", *FIT, "--seed", "7", "--replace",
                         stop_at="before-replace:config.json")
    os.kill(proc.pid, signal.SIGINT)
    os.kill(proc.pid, signal.SIGCONT)
    proc.wait(timeout=120)
    assert proc.returncode == 130, proc.stderr.read()
    assert fit_is_consistent(world / "fit") == 0


# --- 8. tracebacks: plug-ins that do not compile, raise at import, return what is not an array -------

@pytest.mark.parametrize("policy, says", [("broken:act", "SyntaxError"), ("raises:act", "at import"),
                                          ("exits:act", "SystemExit"),
                                          ("plugs:Ragged", "policy plugs:Ragged"),
                                          ("plugs:RaisesInArray", "no array for you")])
def test_a_broken_plugin_ends_in_one_line(plugins, policy, says):
    r = cli("collect", "--policy", policy, "--episodes", "4", "--num-envs", "2", "--dataset", "x",
            "--store", plugins / "store", "--no-progress", cwd=plugins)
    assert says in assert_one_line_error(r)
    assert not (plugins / "store" / "x" / "manifests").exists()


def test_a_predictor_returning_strings_ends_in_one_line(plugins):
    r = cli(*TRAIN, "--safety", "both", "--predictor", "plugs:Strings", "--run-dir", plugins / "run",
            cwd=plugins)
    assert "predictor plugs:Strings failed" in assert_one_line_error(r)


# --- 9, 10. inputs bounded by what is read, numbers that size memory bounded -------------------------

def limited_memory(gib: int = 6):
    import resource

    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (gib << 30, gib << 30))
    return apply


@pytest.mark.parametrize("source", ["/dev/zero", "/dev/urandom", "pipe"])
def test_a_config_that_never_ends_is_refused_after_one_mib(tmp_path, source):
    path = source
    if source == "pipe":
        path = "/dev/stdin"
    feed = subprocess.Popen(["cat", "/dev/zero"], stdout=subprocess.PIPE) if source == "pipe" else None
    try:
        r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "simulate", "--config", path,
                            "--episodes", "4"],
                           capture_output=True, text=True, timeout=120, preexec_fn=limited_memory(),
                           stdin=feed.stdout if feed else None)
    finally:
        if feed:
            feed.kill()
            feed.wait()
    assert "larger than 1 MiB" in assert_one_line_error(r)


@pytest.mark.parametrize("args, name", [
    (("collect", "--policy", "rule", "--episodes", "8", "--num-envs", "100000000", "--dataset", "d",
      "--store", "store"), "num_envs"),
    (("fit-rnn", "--dataset", "d", "--batch-size", "1000000000", "--run-dir", "fit", "--store", "store"),
     "batch_size"),
    (("train-agent", "--safety", "none", "--ddqn.batch-size", "1000000000", "--run-dir", "run"),
     "batch_size")])
def test_numbers_that_size_memory_are_bounded_before_any_work(tmp_path, args, name):
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args, "--no-progress"], capture_output=True,
                       text=True, timeout=300, cwd=tmp_path, preexec_fn=limited_memory())
    assert name in assert_one_line_error(r)
    assert not list(tmp_path.iterdir())


def test_a_plugin_history_that_would_take_gigabytes_is_refused(plugins):
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), *TRAIN, "--safety", "both", "--predictor",
                        "plugs:Huge", "--run-dir", str(plugins / "run")], capture_output=True, text=True,
                       timeout=300, cwd=plugins, preexec_fn=limited_memory())
    assert "1..200" in assert_one_line_error(r)


# --- 12, 13. a plug-in that exits, a plug-in that prints ---------------------------------------------

@pytest.mark.parametrize("policy", ["plugs:Exits", "plugs:ExitsWithMessage"])
def test_a_plugin_that_exits_ends_in_one_line_and_publishes_nothing(plugins, policy):
    r = cli("collect", "--policy", policy, "--episodes", "4", "--num-envs", "2", "--dataset", "x",
            "--store", plugins / "store", "--no-progress", cwd=plugins)
    assert "SystemExit" in assert_one_line_error(r)
    assert not (plugins / "store" / "x" / "manifests").exists()


def test_a_safety_module_that_exits_leaves_no_run_directory(plugins):
    (plugins / "exiting.py").write_text(textwrap.dedent('''
        import sys
        from plugs import Module
        class Exiting(Module):
            def post_action(self, states, actions, next_states, collisions):
                sys.exit(0)
    '''))
    run = plugins / "run"
    r = cli(*TRAIN, "--safety", "handcrafted", "--safety-module", "exiting:Exiting", "--run-dir", run,
            cwd=plugins)
    assert "SystemExit" in assert_one_line_error(r)
    assert not run.exists()


def test_what_a_plugin_prints_does_not_reach_the_json(plugins):
    r = cli(*EVAL, "--policy", "plugs:Chatty", "--out", plugins / "eval", cwd=plugins)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) and "hello from the policy" in r.stderr


# --- 14. a train-agent that fails on its predictor leaves nothing for fit-rnn to take --------------

def test_a_train_agent_refused_on_its_predictor_leaves_no_config(plugins, fitted):
    run = plugins / "run"
    r = cli(*TRAIN, "--safety", "both", "--predictor", "plugs:WrongShape", "--run-dir", run, cwd=plugins)
    assert "predictor plugs:WrongShape" in assert_one_line_error(r)
    assert not run.exists() or not list(run.iterdir())


# --- 15. splits that share windows -----------------------------------------------------------------

def test_splits_from_the_same_seeds_with_another_epsilon_are_refused(tmp_path):
    store = tmp_path / "store"
    base = ("collect", "--policy", "rule", "--episodes", "24", "--num-envs", "4", "--dataset", "d",
            "--store", store, "--no-progress")
    assert cli(*base).returncode == 0
    r = cli(*base, "--parent", "d@v1", "--epsilon", "0.1")
    assert r.returncode == 0, r.stderr
    for name, where in (("val", "episode_id >= 24 and episode_id < 36"), ("test", "episode_id >= 36")):
        f = cli("datasets", "filter", "d@v2", "--where", where, "--as", name, "--store", store)
        assert f.returncode == 0, f.stderr
    r = cli("fit-rnn", "--dataset", "d@v1", "--val-dataset", "val@v1", "--test-dataset", "test@v1",
            "--store", store, "--run-dir", tmp_path / "fit", *FIT)
    assert "are also windows of" in assert_one_line_error(r)


# --- 16. messages ----------------------------------------------------------------------------------

def test_an_agent_run_that_is_a_fit_is_named_as_such(fitted):
    r = cli("evaluate", "--agent", fitted / "fit", "--episodes", "5", "--no-progress")
    assert "holds a run of fit-rnn" in assert_one_line_error(r)


def test_a_report_directory_inside_a_store_is_refused(fitted, tmp_path):
    world = tmp_path / "w"
    shutil.copytree(fitted, world)
    r = cli("evaluate", "--policy", "rule", "--episodes", "5", "--out", world / "store" / "d" / "files",
            "--no-progress")
    assert "inside the dataset" in assert_one_line_error(r)
    gc = cli("datasets", "gc", "--older-than", "0s", "--dry-run", "--store", world / "store", "--json")
    assert gc.returncode == 0 and json.loads(gc.stdout)["removed"] == [], gc.stdout


# --- the training shield's artifact ------------------------------------------------------------------

def test_a_shield_artifact_swapped_before_resume_is_refused(fitted, tmp_path):
    world = tmp_path / "w"
    shutil.copytree(fitted, world)
    artifact = world / "fit" / "predictor.safetensors"
    run = world / "agent"
    r = cli("train-agent", "--safety", "handcrafted", "--episodes", "2", "--eval-every", "2",
            "--eval-episodes", "2", "--shield", f"margin:{artifact}@0.5", "--checkpoint-every", "20",
            "--run-dir", run, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert read_json(run / "config.json")["shield_sha256"] == \
        (world / "fit" / "predictor.safetensors.sha256").read_text().split()[0]
    r = cli("fit-rnn", "--dataset", "d@v1", "--store", world / "store", "--run-dir", world / "fit", *FIT,
            "--seed", "3", "--replace")
    assert r.returncode == 0, r.stderr
    again = cli("train-agent", "--safety", "handcrafted", "--episodes", "4", "--eval-every", "2",
                "--eval-episodes", "2", "--shield", f"margin:{artifact}@0.5", "--checkpoint-every", "20",
                "--run-dir", run, "--resume", "--no-progress")
    assert "shield_sha256" in assert_one_line_error(again)
