"""The trust boundaries (issue 38): user code, lost S3 replies, gc across hosts and clocks, bounded input.

Each test is one numbered case of the issue, driven through the real command line in real
subprocesses: plug-ins are modules written into the test's directory and named as ``module:attribute``;
the S3 cases run through a fault-injecting proxy (:mod:`.s3proxy`) in front of the real local S3
server; the cross-host cases start the publisher in its own UTS or pid namespace (``unshare``, as root)
or give ``gc`` a clock two hours ahead. Every case failed at a9328fa (the figures of that run are in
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
import time
from pathlib import Path

import pytest

from .conftest import ROOT, assert_one_line_error, built_once, cli, read_json
from .s3proxy import FaultProxy, Rule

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


# --- 3. a lost reply to the conditional manifest PUT ------------------------------------------------

@pytest.fixture
def proxy(s3_server, bucket):
    """The fault proxy in front of the test server; yields (proxy, env pointing at it, store URI)."""
    with FaultProxy(s3_server) as p:
        yield p, {"AWS_ENDPOINT_URL": p.url}, f"{bucket}/store"


def versions_of(store: str, env: dict) -> list[str]:
    r = cli("datasets", "list", "--store", store, env=env)
    assert r.returncode == 0, r.stderr
    return [line.split()[0] for line in r.stdout.splitlines() if line.strip()]


def test_a_lost_reply_to_the_manifest_create_does_not_publish_twice(proxy):
    p, env, store = proxy
    p.add(Rule("lose", method="PUT", path_part="/manifests/", header="if-none-match", times=1))
    r = cli(*COLLECT, "--store", store, env=env)
    assert r.returncode == 0 and r.stdout.strip() == "d@v1", r.stderr
    assert versions_of(store, env) == ["d@v1"]
    assert ("PUT", "lose") in {(m, a) for m, path, a in p.log if "/manifests/" in path}


def test_a_publish_whose_every_reply_is_lost_is_found_by_its_rerun(proxy):
    p, env, store = proxy
    p.add(Rule("lose", path_part="/d/manifests/v1.json"))       # the create lands; no reply reaches us
    r = cli(*COLLECT, "--store", store, env=env, timeout=300)
    line = assert_one_line_error(r)
    assert "may be published already" in line
    p.clear()
    again = cli(*COLLECT, "--store", store, env=env)
    assert again.returncode == 0 and again.stdout.strip() == "d@v1", again.stderr
    assert versions_of(store, env) == ["d@v1"]
    shown = cli("datasets", "card", "d@v1", "--store", store, env=env)
    assert shown.returncode == 0, shown.stderr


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


# --- 6. gc across hosts, pid namespaces and clocks ---------------------------------------------------

def start_in_namespace(prefix: list[str], *args, stop_at: str, cwd: Path | None = None
                       ) -> tuple[subprocess.Popen, int]:
    """``PREFIX python cli.py ARGS`` stopped at ``stop_at``; the Popen and the stopped python's host pid."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAFELANE_")}
    env["SAFELANE_STOP_AT"] = stop_at
    proc = subprocess.Popen([*prefix, sys.executable, str(ROOT / "cli.py"), *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} before {stop_at}: {proc.stderr.read()}")
        for pid in _descendants(proc.pid):
            try:
                state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if state == "T":
                return proc, pid
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"never reached {stop_at}")


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            todo += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except OSError:
            pass
    return out


def age(paths, seconds: float) -> None:
    then = time.time() - seconds
    for p in paths:
        os.utime(p, (then, then))


def gc_beside_a_stopped_publisher(tmp_path, prefix: list[str], gc_prefix: tuple = (), older_than="20s",
                                  intent_age_s: float = 30.0, files_age_s: float = 7200.0):
    """A collect stopped before its manifest (in ``prefix``'s namespace), gc run beside it, then let go.

    Returns (the collect's result, gc's JSON, whether the version validates).
    """
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not installed")
    store = tmp_path / "store"
    proc, pid = start_in_namespace(prefix, *COLLECT, "--store", store, stop_at="store:before-manifest")
    try:
        intents = list((store / "d" / "publishing").glob("*.json"))
        assert intents
        age([p for p in (store / "d").rglob("*") if p.is_file() and p not in intents], files_age_s)
        age(intents, intent_age_s)       # last renewed that long ago (the stopped writer renews nothing)
        gc = subprocess.run([*(gc_prefix or (sys.executable,)), str(ROOT / "cli.py"), "datasets", "gc",
                             "--older-than", older_than, "--store", str(store), "--json"],
                            capture_output=True, text=True, timeout=300)
        assert gc.returncode == 0, gc.stderr
    finally:
        os.kill(pid, signal.SIGCONT)
    out, err = proc.communicate(timeout=300)
    valid = proc.returncode == 0 and cli("datasets", "validate", "d@v1", "--store", store).returncode == 0
    return proc.returncode, json.loads(gc.stdout), valid, err


def test_gc_keeps_the_files_of_a_publisher_on_another_host(tmp_path):
    code, gc, valid, err = gc_beside_a_stopped_publisher(
        tmp_path, ["unshare", "--uts", "sh", "-c", 'hostname otherhost && exec "$@"', "sh"])
    assert gc["removed"] == [], gc
    assert code == 0 and valid, err


def test_gc_keeps_the_files_of_a_publisher_in_another_pid_namespace(tmp_path):
    # same hostname; the publisher's process id (4,000,000 in its namespace) names no process here
    prefix = ["unshare", "--pid", "--fork", "--mount-proc", "sh", "-c",
              'echo 3999999 > /proc/sys/kernel/ns_last_pid && "$@"', "sh"]
    code, gc, valid, err = gc_beside_a_stopped_publisher(tmp_path, prefix)
    assert gc["removed"] == [], gc
    assert code == 0 and valid, err


CLOCK_AHEAD = ("-c", "import runpy, sys, time; real = time.time; time.time = lambda: real() + 7200; "
               "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')")


def test_gc_with_a_clock_two_hours_ahead_keeps_a_live_publish(tmp_path):
    code, gc, valid, err = gc_beside_a_stopped_publisher(
        tmp_path, ["unshare", "--uts", "sh", "-c", 'hostname otherhost && exec "$@"', "sh"],
        gc_prefix=(sys.executable, *CLOCK_AHEAD), older_than="1h", intent_age_s=0.0, files_age_s=0.0)
    assert gc["removed"] == [], gc
    assert code == 0 and valid, err


def test_the_host_tag_tells_pid_namespaces_apart():
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not installed")
    code = "from safelane.datasets.intents import HOST_TAG; print(HOST_TAG)"
    here = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    there = subprocess.run(["unshare", "--pid", "--fork", sys.executable, "-c", code], capture_output=True,
                           text=True, check=True).stdout
    assert here.strip() and there.strip() and here != there


# --- 7. push of an edited manifest ----------------------------------------------------------------

def test_push_refuses_a_manifest_edited_within_its_schema(tmp_path):
    src, dst = tmp_path / "a", tmp_path / "b"
    assert cli(*COLLECT, "--store", src).returncode == 0
    manifest = src / "d" / "manifests" / "v1.json"
    data = json.loads(manifest.read_text())
    data["rows"] = 999999
    manifest.write_text(json.dumps(data, indent=1, sort_keys=True))
    line = assert_one_line_error(cli("datasets", "push", "d@v1", "--to", dst, "--store", src))
    assert "does not validate" in line
    assert not (dst / "d" / "manifests").exists() or not list((dst / "d" / "manifests").iterdir())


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


# --- 11. a trickling server ---------------------------------------------------------------------------

def test_a_trickling_server_ends_a_command_within_its_deadline(proxy):
    p, env, store = proxy
    assert cli(*COLLECT, "--store", store, env=env).returncode == 0
    p.add(Rule("trickle", method="GET", bytes_per_s=40.0))
    started = time.monotonic()
    r = cli("datasets", "show", "d@v1", "--store", store, env=env, timeout=200)
    assert "no complete reply within" in assert_one_line_error(r)
    assert time.monotonic() - started < 150        # 330 s at a9328fa; the bound is DEADLINE_S per call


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


def test_a_streamed_fit_names_a_network_failure_as_one(proxy, tmp_path):
    p, env, store = proxy
    many = ("collect", "--policy", "rule", "--episodes", "60", "--num-envs", "30", "--dataset", "d",
            "--no-progress", "--store", store)
    assert cli(*many, env=env).returncode == 0
    p.add(Rule("lose", method="GET", path_part="/d/files/"))   # data files only: the index is read
    r = cli("fit-rnn", "--dataset", "d@v1", "--store", store, "--run-dir", tmp_path / "fit",
            "--memory-mb", "4", *FIT, env=env, timeout=400)
    line = assert_one_line_error(r)
    assert "not a readable Parquet file" not in line and "cannot read" in line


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
