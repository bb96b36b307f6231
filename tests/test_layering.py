"""The layout shows the architecture: commands at the top of ``training/``, services below them.

- a command module (a module at the top of ``training/``) imports no other command module;
- ``training/stages`` (what commands run and pipelines compose), ``training/runtime`` (shared services)
  and ``training/reports`` import no command module; ``runtime`` imports neither stages nor reports,
  and ``reports`` no stage;
- no lower package (``core``, ``rl``, ``datasets``, ``predictor``) imports ``training``;
- the simulator (``rl/highway``) never imports the learner (``rl/agent``).

Imports are read from the source (``ast``), so one inside a function counts as much as one at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TRAINING = ROOT / "training"
COMMAND_MODULES = sorted(p.stem for p in TRAINING.glob("*.py") if p.stem != "__init__")


def imported_modules(path: Path, root: Path = ROOT) -> set[str]:
    """Every ``safelane`` module a file imports, relative imports resolved, anywhere in the file."""
    package = ["safelane", *path.relative_to(root).parent.parts]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            names.add(base)
            names |= {f"{base}.{a.name}" for a in node.names}   # `from pkg import module`
    return {n for n in names if n.startswith("safelane.")}


def _inside(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _commands_imported(path: Path) -> list[str]:
    return sorted(m for m in imported_modules(path)
                  if any(m == f"safelane.training.{c}" or m.startswith(f"safelane.training.{c}.")
                         for c in COMMAND_MODULES))


def test_the_layers_exist_and_every_command_is_a_module_at_the_top():
    assert {"runtime", "reports", "stages"} <= {p.name for p in TRAINING.iterdir() if p.is_dir()}
    from safelane.cli import COMMANDS

    homes = {target.split(":")[0] for target, _ in COMMANDS.values()}
    assert homes == {f"safelane.training.{c}" for c in COMMAND_MODULES}, "a command module that is no command"


@pytest.mark.parametrize("command", COMMAND_MODULES)
def test_a_command_imports_no_other_command(command):
    path = TRAINING / f"{command}.py"
    others = [m for m in _commands_imported(path) if m != f"safelane.training.{command}"]
    assert not others, f"training/{command}.py imports the command module(s) {others}"


@pytest.mark.parametrize("layer, forbidden", [
    ("stages", ()),
    ("runtime", ("safelane.training.stages", "safelane.training.reports")),
    ("reports", ("safelane.training.stages",)),
])
def test_the_layers_below_the_commands_import_no_command(layer, forbidden):
    for path in sorted((TRAINING / layer).rglob("*.py")):
        where = path.relative_to(ROOT)
        assert not _commands_imported(path), f"{where} imports a command module"
        bad = [m for m in imported_modules(path) if any(_inside(m, f) for f in forbidden)]
        assert not bad, f"{where} imports {bad}"


@pytest.mark.parametrize("package", ["core", "rl", "datasets", "predictor"])
def test_no_lower_package_imports_training(package):
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = [m for m in imported_modules(path) if _inside(m, "safelane.training") or m == "safelane.cli"]
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_the_simulator_does_not_know_the_learner():
    for path in sorted((ROOT / "rl" / "highway").rglob("*.py")):
        bad = [m for m in imported_modules(path) if _inside(m, "safelane.rl.agent")]
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_the_reader_sees_relative_absolute_and_in_function_imports(tmp_path):
    """So that a passing layering test means something."""
    sample = tmp_path / "training" / "x.py"
    sample.parent.mkdir()
    sample.write_text("from .collect import collect\nimport safelane.training.evaluate\n"
                      "def f():\n    from safelane.training import fit_rnn\n")
    seen = imported_modules(sample, tmp_path)
    assert {"safelane.training.collect", "safelane.training.evaluate", "safelane.training.fit_rnn"} <= seen
