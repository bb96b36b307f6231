"""The top-level API: docs/api.md runs as written, ``import safelane`` stays light and registers the env."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
API_PAGE = ROOT / "docs" / "api.md"


def fenced(text: str, kind: str) -> list[str]:
    """The bodies of the page's ```KIND blocks, in order."""
    return re.findall(rf"```{kind}\n(.*?)```", text, re.S)


def test_the_api_page_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the page's relative paths (runs/store, runs/agent) land here
    shutil.copytree(ROOT / "examples", tmp_path / "examples")  # as in the repository's root
    text = API_PAGE.read_text()
    for line in fenced(text, "console")[0].strip().splitlines():
        args = shlex.split(line)
        assert args[0] == "safelane", line
        r = run_cli(*args[1:])
        assert r.returncode == 0, (line, r.stderr)
    scope: dict = {}
    for block in fenced(text, "python"):
        exec(compile(block, str(API_PAGE), "exec"), scope)  # noqa: S102 - our own docs
    assert len(scope["some"]) == 4 and len({e.episode_id for e in scope["some"]}) == 4
    assert np.isfinite(scope["ret"]) and scope["done"]
    assert scope["predictor"].predict(scope["states"], scope["actions"]).shape == (3, 2, 20)
    assert len(scope["frame"]) == scope["version"].to_arrow().num_rows
    assert scope["summary"].episodes_done == [2] and (tmp_path / "runs" / "limited" / "config.yaml").is_file()
    module, steps = scope["module"], scope["steps"]  # the SB3 model behind the oracle's shield
    assert steps > 0 and 0 <= scope["foreseen"].overrides <= steps and module.preference is not None
    assert type(scope["model"]).__module__.startswith("stable_baselines3")
    r = run_cli("train-agent", "--resume", "--run-dir", "runs/limited", "--episodes", "3", "--no-progress")
    assert r.returncode == 0, r.stderr  # the page's promise: the command line continues it


def python(code: str) -> str:
    """stdout of ``python -c CODE`` in a fresh interpreter."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_import_safelane_is_light_and_names_its_api():
    heavy = ("numpy", "torch", "gymnasium", "numba", "pyarrow")
    out = python(f"import sys, safelane; print(safelane.__version__); "
                 f"print(sorted(m for m in {heavy} if m in sys.modules))")
    version, heavy = out.splitlines()
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", version) and heavy == "[]"
    import safelane

    assert set(safelane.__all__) <= set(dir(safelane))
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        safelane.nothing  # noqa: B018


@pytest.mark.parametrize("order", ["safelane first", "gymnasium first"])
def test_importing_safelane_registers_the_env_without_the_simulator(order):
    imports = "import safelane, gymnasium" if order == "safelane first" else "import gymnasium, safelane"
    out = python(f"{imports}; import sys; spec = gymnasium.spec('safelane/Highway-v0'); "
                 "print(spec.entry_point, spec.max_episode_steps, 'safelane.rl.highway.sim' in sys.modules); "
                 "env = gymnasium.make('safelane/Highway-v0'); print(env.reset(seed=1)[0].shape)")
    assert out.splitlines() == ["safelane.rl.highway.env:HighwayEnv 200 False", "(20,)"]


def test_the_spec_s_episode_limit_is_the_default_highway_s():
    from safelane.core.registration import MAX_EPISODE_STEPS
    from safelane.rl.highway.config import HighwayConfig

    assert MAX_EPISODE_STEPS == HighwayConfig().episode_steps
