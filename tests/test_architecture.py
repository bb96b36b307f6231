"""The layering promises: what each package may import, and one source for every option."""

from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from safelane.cli import COMMANDS, _load
from safelane.core.options import build_parser, field_docs, field_help

ROOT = Path(__file__).resolve().parents[1]


def test_datasets_and_predictor_import_neither_gymnasium_nor_the_simulator():
    code = ("import sys, safelane.datasets, safelane.predictor, safelane.datasets.store, "
            "safelane.datasets.validate, safelane.datasets.mcap_versions, safelane.predictor.metrics, "
            "safelane.predictor.report; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('gymnasium', 'numba') "
            "or m.startswith(('safelane.rl.highway.sim', 'safelane.rl.highway.kernel', "
            "'safelane.rl.agent'))]; "
            "print(bad); assert not bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


SIMULATOR = ("gymnasium", "safelane.rl.highway.env", "safelane.rl.highway.sim", "safelane.rl.highway.kernel")


INSIDE_FUNCTIONS = {"datasets/exports.py": ("gymnasium",)}
"""Imports a module may make only inside a function: the Minari export builds gymnasium spaces."""


def test_the_imports_allowed_inside_functions_are_made_only_there():
    for name, modules in INSIDE_FUNCTIONS.items():
        tree = ast.parse((ROOT / name).read_text())
        top = {a.name for node in tree.body if isinstance(node, ast.Import) for a in node.names} | \
            {node.module for node in tree.body if isinstance(node, ast.ImportFrom)}
        assert not top & set(modules), name
        assert set(modules) <= _imports(ROOT / name), f"{name} no longer imports {modules}"


@pytest.mark.parametrize("package, forbidden", [
    ("rl", ("safelane.predictor", "safelane.training", "safelane.datasets", "safelane.cli", "pyarrow",
            "lightning", "safelane.shield")),
    ("core", ("safelane.rl", "safelane.datasets", "safelane.predictor", "safelane.training", "safelane.cli",
              "safelane.shield", "torch", "gymnasium", "numba")),
    ("datasets", ("safelane.predictor", "safelane.training", "safelane.cli", "lightning", "safelane.rl.agent",
                  "safelane.shield", *SIMULATOR)),
    ("predictor", ("safelane.training", "safelane.cli", "safelane.rl.agent", "safelane.shield", *SIMULATOR)),
    ("shield", ("safelane.training", "safelane.cli")),
])
def test_each_package_imports_only_in_the_intended_direction(package, forbidden):
    for path in sorted((ROOT / package).rglob("*.py")):
        allowed = INSIDE_FUNCTIONS.get(str(path.relative_to(ROOT)), ())
        bad = [m for m in _imports(path) if m.startswith(forbidden) and m not in allowed]
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def _leaves(cls, prefix=()):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            yield from _leaves(hints[f.name], prefix if f.metadata.get("flatten") else (*prefix, f.name))
        else:
            yield cls, f, (*prefix, f.name)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_config_field_of_every_command_is_an_option_with_its_docstring(name):
    command = _load(name)
    help_text = build_parser(name, command).format_help()
    text, squashed = " ".join(help_text.split()), "".join(help_text.split())  # wrapping may split at "-"
    for cls, f, path in _leaves(command.config):
        doc = " ".join(field_help(f, field_docs(cls).get(f.name, "")).split())
        assert doc, f"{cls.__name__}.{f.name} has no docstring"
        if f.metadata.get("positional"):
            assert f.name.upper() in text
        else:
            assert "--" + ".".join(p.replace("_", "-") for p in path) in text, (name, path)
        assert "".join(doc.split()) in squashed, (name, path, doc)


def test_the_command_line_holds_no_option_declarations():
    assert "add_argument" not in (ROOT / "cli.py").read_text()


HEAVY = ("torch", "lightning", "numba", "pyarrow", "matplotlib", "gymnasium", "ray", "pandas")


def test_every_help_starts_without_the_heavy_libraries():
    """``--help`` builds the parser from the typed configs alone (``benchmarks/bench_cli.py`` times it)."""
    code = ("import sys; from safelane.cli import COMMANDS, _load; from safelane.core.options import "
            "build_parser\nfor name in COMMANDS: build_parser(name, _load(name)).format_help()\n"
            f"bad = sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))\n"
            "print(bad); assert not bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_ray_is_imported_only_by_the_ray_backend():
    """Ray is an optional extra (safelane[scale]): the commands import it only when --backend ray runs."""
    importers = [str(p.relative_to(ROOT)) for package in ("core", "rl", "datasets", "predictor", "training")
                 for p in sorted((ROOT / package).rglob("*.py")) if any(m.split(".")[0] == "ray"
                                                                        for m in _imports(p))]
    assert importers == ["training/runtime/ray_backend.py"]
    code = ("import sys, safelane.cli, safelane.training.collect, safelane.training.evaluate, "
            "safelane.training.reproduce; bad = [m for m in sys.modules if m.split('.')[0] == 'ray' "
            "or m == 'safelane.training.runtime.ray_backend']; print(bad); assert not bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
