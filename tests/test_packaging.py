"""The wheel carries every sub-package under the safelane import root (docs/architecture.md)."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_contains_every_package(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps",
                    "--no-build-isolation", "-q", "-w", str(tmp_path)], check=True, timeout=300)
    wheel = next(tmp_path.glob("safelane-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = ("cli.py", "core/__init__.py", "rl/__init__.py", "rl/highway/kernel.py", "rl/highway/env.py",
               "rl/agent/trainer.py", "datasets/__init__.py", "predictor/__init__.py", "training/__init__.py",
               "training/simulate.py")
    for module in modules:
        assert f"safelane/{module}" in names
    assert not any(n.startswith(("safelane/tests", "tests/", "safelane/benchmarks")) for n in names)
    skip = {"tests", "build", ".venv", "benchmarks", "examples"}
    on_disk = {p.parent.relative_to(ROOT).as_posix() for p in ROOT.rglob("*/__init__.py")
               if not skip & set(p.relative_to(ROOT).parts)}
    in_wheel = {n.removeprefix("safelane/").removesuffix("/__init__.py") for n in names
                if n.startswith("safelane/") and n.endswith("/__init__.py")}
    assert on_disk <= in_wheel, sorted(on_disk - in_wheel)


def test_console_script_and_cli_are_the_same_program():
    from importlib.metadata import entry_points

    import safelane.cli

    (script,) = [e for e in entry_points(group="console_scripts") if e.name == "safelane"]
    assert script.load() is safelane.cli.main
    installed = Path(sys.executable).parent / "safelane"
    for program in ([str(installed)], [sys.executable, str(ROOT / "cli.py")]):
        r = subprocess.run([*program, "datasets", "--help"], capture_output=True, text=True)
        assert r.returncode == 0 and "export-mcap" in r.stdout, r.stderr
