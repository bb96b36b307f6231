"""Every command example in the README and docs/ goes through the real command line as written.

A documented line is ``python cli.py ...`` or ``safelane ...`` in a fenced shell block (continued with
``\\``; a ``# comment`` after it is dropped), or an inline code span of one with options. ``[...]``
marks optional parts and ``a|b`` alternatives, so each line stands for a few command lines: without its
optional parts, with all of them (their placeholders filled in, :data:`PLACEHOLDERS`), and one per
alternative. Every one of them must parse into the command's typed config with all its checks (the
default suite); the slow suite runs the README's lines for real in an empty working directory, each as
written with only scale options appended (:data:`SMALLER`; a later option wins), so the relative paths
and the dataset names are what runs.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from .conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_BLOCK = re.compile(r"```(?:bash|console|sh)\n(.*?)```", re.S)
INLINE = re.compile(r"(?<!`)`((?:python cli\.py|safelane) [a-z-]+(?: [a-z-]+)? --[^`]*)`(?!`)")

PLACEHOLDERS = {
    ("--store", "DIR"): "data", ("--predictor", "P"): "runs/pred/predictor.safetensors",
    ("--risk-threshold", "P"): "0.5", ("--ray-address", "HEAD:6379"): "127.0.0.1:6379",
    ("--init-from", "ARTIFACT"): "runs/pred/predictor.safetensors",
    ("--from-predictor", "ARTIFACT"): "runs/pred/predictor.safetensors", ("--modes", "K"): "3",
    ("--seeds", "N"): "2", ("--workers", "N"): "2", ("--as", "NAME"): "kept", ("--as", "PREFIX"): "parts",
}
"""(option, placeholder) of a documented line -> the value a test gives it."""


def documented_lines() -> list[tuple[str, str]]:
    """(page, command line) of every documented command, in page order."""
    found = []
    for page in PAGES:
        for block in SHELL_BLOCK.findall(page.read_text()):
            joined = re.sub(r"\\\n\s*", " ", block)
            for line in joined.splitlines():
                line = line.strip()
                if line.startswith(("python cli.py ", "safelane ")):
                    found.append((page.name, line))
        found += [(page.name, span) for span in INLINE.findall(page.read_text().replace("\n", " "))]
    return found


def _optional_groups(text: str) -> tuple[str, str]:
    """``text`` without its ``[...]`` parts, and with all of them (brackets dropped)."""
    bare = text
    while "[" in bare:
        bare = re.sub(r"\s*\[[^\[\]]*\]", "", bare)
    return bare, text.replace("[", " ").replace("]", " ")


def variants(line: str) -> list[list[str]]:
    """The command lines one documented line stands for, as argument lists (program name dropped)."""
    line = re.sub(r"\s+#\s.*$", "", line)
    out = []
    for text in _optional_groups(line):
        args = shlex.split(text)
        args = args[2:] if args[0] == "python" else args[1:]
        filled = [PLACEHOLDERS.get((args[i - 1], a), a) if i else a for i, a in enumerate(args)]
        alternatives = [i for i, a in enumerate(filled) if re.fullmatch(r"[a-z]+(\|[a-z]+)+", a)]
        if not alternatives:
            out.append(filled)
            continue
        (at,) = alternatives
        out += [filled[:at] + [choice] + filled[at + 1:] for choice in filled[at].split("|")]
    return [v for i, v in enumerate(out) if v not in out[:i]]


def parsed(args: list[str]):
    """The command's typed config from ``args`` through the CLI's own parser."""
    from safelane import cli as entry
    from safelane.core.options import parse_command

    name, rest, _ = entry._select(list(args))
    assert name is not None, args
    config, _ = parse_command(name, entry._load(name), rest)
    return config


CASES = [(page, line, args) for page, line in documented_lines() for args in variants(line)]


def test_the_pages_document_commands_at_all():
    pages = {page for page, _, _ in CASES}
    assert {"README.md", "api.md", "datasets.md", "scale.md"} <= pages and len(CASES) > 60


@pytest.mark.parametrize("page, line, args", CASES, ids=[f"{p}:{' '.join(a)[:60]}" for p, _, a in CASES])
def test_every_documented_command_parses_as_written(page, line, args, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative paths as written; nothing the line names exists yet
    if "--config" in args:  # the README writes that file with the line before it
        (tmp_path / "runs" / "a").mkdir(parents=True)
        (tmp_path / "runs" / "a" / "config.yaml").write_text("episodes: 10\n")
    try:
        parsed(args)
    except SystemExit as exc:  # argparse: an unknown option or a value that does not parse
        pytest.fail(f"{page}: `{line}` does not parse ({args}): exit {exc.code}")


SMALLER = {
    "simulate": ["--episodes", "64"],
    "train-agent": ["--episodes", "2", "--eval-episodes", "2"],
    "evaluate": ["--episodes", "10", "--num-envs", "5"],
    "record": ["--episodes", "1"],
    "collect": ["--episodes", "40", "--num-envs", "20"],
    "fit-rnn": ["--max-epochs", "1"],
    "shield-report": ["--episodes", "10", "--num-envs", "5"],
    "iterate": ["--iterations", "1", "--episodes-per-iteration", "2", "--collect-episodes", "20",
                "--fit-max-epochs", "1", "--bootstrap-max-epochs", "1", "--eval-episodes", "5"],
}
"""Scale options appended to a documented line that runs for real (the last occurrence of an option wins)."""

SETUP = {
    "datasets merge rollouts@v2 other@v1": ["collect", "--policy", "rule", "--dataset", "other"],
    "datasets compact rollouts@v5": ["collect", "--agent", "runs/hc", "--dataset", "rollouts", "--parent",
                                     "rollouts@v{n}"],
    "--dataset big@v1": ["collect", "--policy", "rule", "--dataset", "big"],
    "--dataset other-rollouts@v1": ["collect", "--policy", "rule", "--dataset", "other-rollouts"],
    "third@v1": ["collect", "--policy", "rule", "--dataset", "third"],
}
"""Inputs the README takes as given (a version of another dataset, a fifth version), made before the line."""

NOT_RUN_HERE = ("--backend ray", "s3://", "--accelerator gpu", "reproduce", "--logger tensorboard")
"""Lines whose real run needs a cluster, an object store, a GPU or hours; each is parsed above, and runs
for real in its own test (tests/training/test_ray_backend.py, tests/datasets/test_s3.py, the
reproduce and tensorboard tests) or as ``make run``."""


ONE_RUN_DIR = ("train-agent", "fit-rnn", "iterate")
"""Commands whose documented line writes one run directory (a second run into it is refused)."""

ORDER = ("train-agent --run-dir runs/a", "train-agent --config", "simulate",
         "train-agent --safety handcrafted", "evaluate", "collect", "datasets list", "datasets show",
         "datasets validate", "datasets diff", "fit-rnn --dataset rollouts@v1", "datasets", "fit-rnn",
         "predictor-report", "shield-report", "export-predictor",
         "evaluate --policy examples.policies:TimeGap --shield", "train-agent --safety both", "record",
         "iterate")
"""The order the walk-through runs in (by the longest key a line begins with): each line's inputs exist
when it runs."""


def walk_through() -> list[list[str]]:
    """The README's command lines that run here, in :data:`ORDER`, as argument lists.

    Each documented line runs without its optional parts and, where that does not need what this machine
    lacks, with all of them; except for the commands whose full form would write the run directory the
    bare one just made (:data:`ONE_RUN_DIR`: parsed above, not run twice).
    """
    runs = []
    for _, line in (x for x in documented_lines() if x[0] == "README.md"):
        expanded = variants(line)
        bare, full = expanded[0], expanded[-1]
        both = [bare] if full == bare or bare[0] in ONE_RUN_DIR else [bare, full]
        runs += [v for v in both if not any(skip in " ".join(v) for skip in NOT_RUN_HERE)]
    def rank(args: list[str]) -> int:
        keys = [(len(key), i) for i, key in enumerate(ORDER) if " ".join(args).startswith(key)]
        return max(keys)[1] if keys else len(ORDER)

    return sorted(runs, key=rank)  # stable: the README's order within a rank


@pytest.mark.slow  # about a minute: the README's commands, run for real
def test_the_readme_walk_through_runs_as_written(tmp_path, monkeypatch):
    pytest.importorskip("imageio")
    monkeypatch.chdir(tmp_path)
    made: set[str] = set()
    for args in walk_through():
        text = " ".join(args)
        for key, setup in SETUP.items():
            if key in text and key not in made:
                made.add(key)
                steps = [setup] if "{n}" not in " ".join(setup) else \
                    [[a.format(n=n) for a in setup] for n in (2, 3, 4)]
                for step in steps:
                    r = run_cli(*step, *SMALLER["collect"], "--no-progress")
                    assert r.returncode == 0, (key, r.stderr)
        quiet = ["--no-progress"] if args[0] in SMALLER and args[0] != "record" else []  # record has no bars
        r = run_cli(*args, *SMALLER.get(args[0], []), *quiet)
        assert r.returncode == 0, (text, r.stdout[-500:], r.stderr[-2000:])


MENTION = re.compile(r"`(?:safelane |python cli\.py )?(datasets [a-z][a-z-]*|[a-z][a-z-]+)(?: [^`]*)?`")


def test_every_command_and_action_the_pages_name_exists_and_every_one_is_documented():
    """A code span that starts like a command (``datasets lineage``, ``fit-rnn --x``) names a real one."""
    from safelane import cli as entry

    commands = set(entry.COMMANDS)
    named = set()
    for page in PAGES:
        for match in MENTION.finditer(page.read_text()):
            name, span = match.group(1), match.group(0)
            if name in ("python", "safelane"):  # `python cli.py --help`
                continue
            if name.startswith("datasets ") or span.startswith(("`safelane ", "`python cli.py ")):
                assert name in commands, f"{page.name} names {name!r}, which the command line lacks"
            named.add(name)
    for _, line in documented_lines():  # the shell blocks' lines
        words = line.removeprefix("python cli.py ").removeprefix("safelane ").split()
        named.add(" ".join(words[:2]) if words[0] == "datasets" else words[0])
    readme = (ROOT / "README.md").read_text()
    assert not [c for c in commands if c not in readme], "commands the README never names"
    assert commands <= named, f"never shown as code: {sorted(commands - named)}"
