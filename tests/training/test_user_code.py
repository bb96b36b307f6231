"""Your own policy on the command line (``module:attribute``): collected, evaluated, recorded, checked."""

from __future__ import annotations

import hashlib
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from safelane.datasets.store import DatasetStore
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states

from ..conftest import run_cli

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = "examples.policies:TimeGap"


def example_commands() -> list[list[str]]:
    """The commands in examples/policies.py's docstring."""
    text = (ROOT / "examples" / "policies.py").read_text()
    return [line.split()[1:] for line in text.splitlines() if line.strip().startswith("safelane ")]


def test_the_example_policy_is_collected_and_evaluated_as_its_docstring_says(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # `examples` imports from the working directory, as in the docstring
    collect, evaluate = example_commands()
    store, out = tmp_path / "store", tmp_path / "eval"
    r = run_cli(*[str(store) if a == "runs/store" else a for a in collect], "--no-progress")
    assert r.returncode == 0, r.stderr
    provenance = DatasetStore(store).manifest("timegap@v1").provenance
    source = hashlib.sha256((ROOT / "examples" / "policies.py").read_bytes()).hexdigest()
    assert provenance["policy"] == EXAMPLE and provenance["policy_code_sha256"] == source
    frame = DatasetStore(store).read_pandas("timegap@v1")
    states = np.stack(frame["state"].to_numpy())
    from examples.policies import TimeGap

    chosen = TimeGap(HighwayConfig()).act(normalize_states(states, HighwayConfig()), states)
    np.testing.assert_array_equal(frame["policy_action"].to_numpy(), chosen)  # the rows are its choices
    r = run_cli(*[str(out) if a == "runs/eval-timegap" else a for a in evaluate], "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    assert {row["policy"] for row in rows} == {EXAMPLE} and sum(row["episodes"] for row in rows) == 30
    assert json.loads((out / "policies.json").read_text()) == [{"policy": EXAMPLE, "source_sha256": source}]


def test_the_example_policy_is_recorded(tmp_path, monkeypatch):
    pytest.importorskip("imageio")
    monkeypatch.chdir(ROOT)
    r = run_cli("record", "--policy", EXAMPLE, "--episodes", "1", "--format", "gif", "--out", tmp_path / "v")
    assert r.returncode == 0, r.stderr
    assert len(list((tmp_path / "v").glob("*.gif"))) == 1
    source = hashlib.sha256((ROOT / "examples" / "policies.py").read_bytes()).hexdigest()
    assert json.loads((tmp_path / "v" / "policies.json").read_text()) == [
        {"policy": EXAMPLE, "source_sha256": source}]


def refused_in_one_line(tmp_path, monkeypatch, module: str, source: str, message: str, *args) -> None:
    """Write ``module.py`` into the working directory ``tmp_path``, run ARGS, expect one error line."""
    (tmp_path / f"{module}.py").write_text(textwrap.dedent(source))
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    r = run_cli(*args)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr


BROKEN = '''
import numpy as np

class Raises:
    def act(self, obs, states):
        raise RuntimeError("no idea what to do")

class Floats:
    def act(self, obs, states):
        return np.zeros(len(obs))

def make_bad_factory(config):
    raise ValueError("wants another config")

not_a_policy = 3
'''


@pytest.mark.parametrize("policy, message", [
    ("brokenpolicies:Raises", "policy brokenpolicies:Raises failed: RuntimeError: no idea what to do"),
    ("brokenpolicies:Floats", "brokenpolicies:Floats must return 4 integer actions in 0..7, got float64"),
    ("brokenpolicies:make_bad_factory", "failed: ValueError: wants another config"),
    ("brokenpolicies:not_a_policy", "has no act(obs, states) method and cannot be called"),
    ("brokenpolicies:Missing", "brokenpolicies has no attribute Missing"),
    ("nosuchmodule:Policy", "cannot import nosuchmodule"),
    ("just-a-name", "policy must be agent, rule, random or module:attribute of your own, got 'just-a-name'"),
])
def test_a_broken_policy_is_one_line_and_publishes_nothing(tmp_path, monkeypatch, policy, message):
    refused_in_one_line(tmp_path, monkeypatch, "brokenpolicies", BROKEN, message,
                        "collect", "--policy", policy, "--episodes", "4", "--num-envs", "4", "--dataset", "b",
                        "--store", "store", "--no-progress")
    assert not (tmp_path / "store" / "b" / "manifests").exists() or \
        not list((tmp_path / "store" / "b" / "manifests").iterdir())


def test_the_example_predictor_drives_the_learned_module_as_its_docstring_says(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    text = (ROOT / "examples" / "predictors.py").read_text()
    (command,) = [line.split()[1:] for line in text.splitlines() if line.strip().startswith("safelane ")]
    run = tmp_path / "cv"
    r = run_cli(*[str(run) if a == "runs/cv" else a for a in command], "--no-progress")
    assert r.returncode == 0, r.stderr
    config = json.loads((run / "config.json").read_text())
    source = hashlib.sha256((ROOT / "examples" / "predictors.py").read_bytes()).hexdigest()
    assert config["predictor"] == "examples.predictors:Physics" and config["predictor_sha256"] == source
    import csv

    with open(run / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 and sum(int(row["violations_dynamic"]) for row in rows) > 0  # it flags steps


PREDICTORS = '''
import numpy as np

class NoMetadata:
    def predict(self, states, actions):
        return states[:, -1:]

class WrongShape:
    metadata = {"history": 2, "horizon": 3}
    def predict(self, states, actions):
        return states[:, -1:]

class Raises:
    metadata = {"history": 1, "horizon": 2}
    def predict(self, states, actions):
        raise KeyError("lane")
'''


@pytest.mark.parametrize("predictor, message", [
    ("brokenpredictors:NoMetadata", "needs metadata with integers 'history' and 'horizon' in 1..200"),
    ("brokenpredictors:WrongShape", "must return finite states of shape (1, 3, 20), got shape (1, 1, 20)"),
    ("brokenpredictors:Raises", "predictor brokenpredictors:Raises failed: KeyError: 'lane'"),
])
def test_a_broken_predictor_is_one_line(tmp_path, monkeypatch, predictor, message):
    refused_in_one_line(tmp_path, monkeypatch, "brokenpredictors", PREDICTORS, message,
                        "train-agent", "--safety", "both", "--predictor", predictor, "--episodes", "1",
                        "--run-dir", "run", "--no-progress")


def docstring_command(example: str) -> list[str]:
    """The one ``safelane`` command in the docstring of ``examples/EXAMPLE.py``."""
    text = (ROOT / "examples" / f"{example}.py").read_text()
    (command,) = [line.split()[1:] for line in text.splitlines() if line.strip().startswith("safelane ")]
    return command


def test_the_example_safety_module_trains_as_its_docstring_says(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    run = tmp_path / "limit"
    r = run_cli(*[str(run) if a == "runs/limit" else a for a in docstring_command("safety")],
                "--no-progress")
    assert r.returncode == 0, r.stderr
    config = json.loads((run / "config.json").read_text())
    source = hashlib.sha256((ROOT / "examples" / "safety.py").read_bytes()).hexdigest()
    assert (config["safety_module"], config["safety_module_sha256"]) == ("examples.safety:SpeedLimit", source)
    import csv

    with open(run / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 and {"overrides_speed_limit", "violations_speed_limit"} <= set(rows[0])


def test_the_example_safety_module_replaces_acceleration_past_its_limit(monkeypatch):
    import gymnasium as gym

    import safelane

    monkeypatch.syspath_prepend(str(ROOT))
    from examples.safety import SpeedLimit

    env = safelane.SafetyShield(gym.make(safelane.ENV_ID), module=SpeedLimit(HighwayConfig(), limit_mps=22.0),
                                penalty=0.5)
    env.reset(seed=3)
    _, reward, *_, info = env.step(1)  # accelerate at the ego's (>= 22 m/s) speed
    assert info["override"] and info["policy_action"] == 1 and reward <= -0.5 and env.overrides == 1




def test_a_safety_module_s_state_is_checkpointed_and_a_changed_source_is_refused_on_resume(tmp_path,
                                                                                            monkeypatch):
    import safelane
    from safelane.core.options import dump_config
    from safelane.training.stages import agent
    from safelane.training.train_agent import TrainAgentOptions

    (tmp_path / "countingmodule.py").write_text(MODULES)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = safelane.TrainAgentConfig(episodes=2, checkpoint_every_steps=50, eval_episodes=1,
                                    safety_module="countingmodule:Counting")
    options = dump_config(TrainAgentOptions(Path("run"), run=cfg))
    agent.train_agent(cfg, Path("run"), progress=False, max_steps=120, options=options)  # "killed" at 120
    safelane.train_agent(cfg, "run", resume=True, progress=False)
    import countingmodule

    assert countingmodule.Counting.loaded == 120  # the state its checkpoint held
    (tmp_path / "countingmodule.py").write_text(MODULES + "\n# edited\n")
    r = run_cli("train-agent", "--resume", "--run-dir", "run", "--episodes", "3", "--no-progress")
    assert r.returncode == 2 and "config differs in safety_module_sha256" in r.stderr, r.stderr


MODULES = '''
import numpy as np
from safelane.rl.agent.safety import PreActionVerdict

class Base:
    name = "mine"
    penalty = 1.0
    def pre_action(self, states, actions):
        n = len(actions)
        return PreActionVerdict(np.zeros(n, bool), actions, np.ones(n))
    def post_action(self, states, actions, next_states, collisions):
        return None
    def episode_start(self, mask):
        pass
    def arrays(self):
        return {}
    def load(self, arrays):
        pass

class Nameless(Base):
    name = None

class Handcrafted(Base):
    name = "handcrafted"

class NegativePenalty(Base):
    penalty = -1.0

class Raises(Base):
    def pre_action(self, states, actions):
        raise IndexError("slot 7")

class BadReplacement(Base):
    def pre_action(self, states, actions):
        n = len(actions)
        return PreActionVerdict(np.ones(n, bool), np.full(n, 9), np.ones(n))

class NoLoad(Base):
    load = None

class Counting(Base):
    """Overrides nothing; counts the steps it saw in its checkpointed state."""
    name = "counting"
    loaded = None
    def __init__(self, config):
        self.seen = np.zeros(1, dtype=np.int64)
    def pre_action(self, states, actions):
        self.seen += len(actions)
        return super().pre_action(states, actions)
    def arrays(self):
        return {"seen": self.seen.copy()}
    def load(self, arrays):
        Counting.loaded = int(arrays["seen"][0])
        self.seen = arrays["seen"].copy()
'''


@pytest.mark.parametrize("module, safety, message", [
    ("mods:Nameless", "handcrafted", "needs a name: a lower-case identifier other than handcrafted"),
    ("mods:Handcrafted", "handcrafted", "got 'handcrafted'"),
    ("mods:NegativePenalty", "handcrafted", "needs a penalty R >= 0 (a number), got -1.0"),
    ("mods:NoLoad", "handcrafted", "safety module mods:NoLoad has no load method"),
    ("mods:Raises", "handcrafted", "safety module mods:Raises failed in pre_action: IndexError: slot 7"),
    ("mods:BadReplacement", "handcrafted", "replacement must be 1 integer actions in 0..7, got int64"),
    ("mods:Base", "none", "a safety module needs a shielded variant (handcrafted or both), not 'none'"),
    ("mods", "handcrafted", "safety module must be module:attribute, got 'mods'"),
])
def test_a_broken_safety_module_is_one_line(tmp_path, monkeypatch, module, safety, message):
    refused_in_one_line(tmp_path, monkeypatch, "mods", MODULES, message,
                        "train-agent", "--safety", safety, "--safety-module", module, "--episodes", "1",
                        "--run-dir", "run", "--no-progress")
