"""The layout shows the architecture: commands at the top of ``training/``, services below them.

- a command module (a module at the top of ``training/``) imports no other command module;
- ``training/stages`` (what commands run and pipelines compose), ``training/runtime`` (shared services)
  and ``training/reports`` import no command module; ``runtime`` imports neither stages nor reports,
  and ``reports`` no stage;
- no lower package (``core``, ``rl``, ``datasets``, ``predictor``) imports ``training``;
- the simulator (``rl/highway``) never imports the learner (``rl/agent``);
- the shield room (``shield``: risk sources, the predictive and learned shields, their registry) sits
  between ``predictor`` and ``training``: it imports neither ``training`` nor ``cli``, no lower package
  imports it (the trainer sees the ``SafetyModule`` protocol of ``rl.agent.safety`` only), and the
  built-in sources' names are written once, in its registry.

Imports are read from the source (``ast``), so one inside a function counts as much as one at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TRAINING = ROOT / "training"
COMMAND_MODULES = sorted(p.stem for p in TRAINING.glob("*.py") if p.stem != "__init__")


def _typing_only(tree: ast.Module) -> set[int]:
    """The ids of the nodes inside ``if TYPE_CHECKING:`` blocks (imports never run)."""
    return {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and
            isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"
            for stmt in node.body for n in ast.walk(stmt)}


def imported_modules(path: Path, root: Path = ROOT, at_run_time: bool = False) -> set[str]:
    """Every ``safelane`` module a file imports, relative imports resolved, anywhere in the file.

    With ``at_run_time``, not those under ``if TYPE_CHECKING:`` (for import cycles, which only run-time
    imports can make).
    """
    package = ["safelane", *path.relative_to(root).parent.parts]
    names: set[str] = set()
    tree = ast.parse(path.read_text())
    skip = _typing_only(tree) if at_run_time else set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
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


def test_the_shield_room_sits_between_the_predictor_and_the_commands():
    for path in sorted((ROOT / "shield").rglob("*.py")):
        bad = [m for m in imported_modules(path) if _inside(m, "safelane.training") or m == "safelane.cli"]
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"
    for package in ("core", "rl", "datasets", "predictor"):
        for path in sorted((ROOT / package).rglob("*.py")):
            bad = [m for m in imported_modules(path) if _inside(m, "safelane.shield")]
            assert not bad, f"{path.relative_to(ROOT)} imports {bad} (the shield room is above it)"


def test_the_risk_sources_are_named_once_in_the_registry():
    """Help, checks and docs read ``shield.specs.SOURCES``; no module restates the list."""
    from safelane.shield.specs import SOURCES

    spelled = [k.written for k in SOURCES if k.argument is not None]
    for path in sorted(p for p in ROOT.rglob("*.py") if not {".venv", "build", "tests"} & set(p.parts)):
        if path.relative_to(ROOT).as_posix() == "shield/specs.py":
            continue
        text = path.read_text()
        listed = [w for w in spelled if w in text]  # a module may name the one or two sources it builds
        assert len(listed) < len(spelled), f"{path.relative_to(ROOT)} lists the risk sources {listed} (use " \
            "the registry)"


def test_the_simulator_does_not_know_the_learner():
    for path in sorted((ROOT / "rl" / "highway").rglob("*.py")):
        bad = [m for m in imported_modules(path) if _inside(m, "safelane.rl.agent")]
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def _modules() -> dict[str, Path]:
    """Every module of the package (not tests, benchmarks or cli.py), by dotted name."""
    skip = {".venv", "build", "tests", "benchmarks", "__pycache__"}
    paths = [p for p in ROOT.rglob("*.py")
             if not skip & set(p.relative_to(ROOT).parts) and p.name != "cli.py"]
    return {"safelane." + ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
            for p in paths}


def import_cycles(modules: dict[str, Path], root: Path = ROOT) -> list[list[str]]:
    """The groups of modules that import one another at run time, in a circle (Tarjan's algorithm)."""
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for imported in imported_modules(path, root, at_run_time=True):
            while imported and imported not in modules:   # `from pkg.mod import name` -> pkg.mod
                imported = imported.rpartition(".")[0]
            if imported and imported != name and not modules[imported].name == "__init__.py":
                targets.add(imported)
        graph[name] = targets
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while group[-1:] != [v]:
                group.append(stack.pop())
            if len(group) > 1:
                cycles.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_no_modules_import_one_another_in_a_circle():
    """An import hidden inside a function still closes a circle (the predictor's features, baselines
    and metrics did, through ``Normalizer.fit``): the normalization now sits above all three."""
    assert import_cycles(_modules()) == []


def test_the_cycle_finder_finds_a_circle_hidden_in_a_function(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("from safelane.pkg.b import x\n")
    (tmp_path / "pkg" / "b.py").write_text("x = 1\ndef f():\n    from safelane.pkg import a\n")
    (tmp_path / "pkg" / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                           "    from safelane.pkg import a\n")
    modules = {f"safelane.pkg.{n}": tmp_path / "pkg" / f"{n}.py" for n in "abc"}
    assert import_cycles(modules, tmp_path) == [["safelane.pkg.a", "safelane.pkg.b"]]


def test_the_reader_sees_relative_absolute_and_in_function_imports(tmp_path):
    """So that a passing layering test means something."""
    sample = tmp_path / "training" / "x.py"
    sample.parent.mkdir()
    sample.write_text("from .collect import collect\nimport safelane.training.evaluate\n"
                      "def f():\n    from safelane.training import fit_rnn\n")
    seen = imported_modules(sample, tmp_path)
    assert {"safelane.training.collect", "safelane.training.evaluate", "safelane.training.fit_rnn"} <= seen
