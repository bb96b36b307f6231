"""Bad-input matrix over every command's options: one line on stderr, exit 2, nothing created.

The commands run in-process (``safelane.cli.main``) so that hundreds of inputs stay fast; an
uncaught exception would fail the case with its traceback. Property-based cases draw ids, numbers
and paths with hypothesis.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from safelane.cli import main

from .conftest import tree

pytestmark = pytest.mark.slow


def run(capsys, args) -> tuple[int, str, str]:
    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:  # argparse
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_refused(capsys, args, where: Path) -> None:
    before = tree(where)
    code, out, err = run(capsys, args)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "error" in lines[0], (args, code, err)
    assert tree(where) == before, f"{args} created files"
    assert not [p for p in where.rglob("*") if p.is_dir() and not any(p.iterdir())], "empty dirs left"


@pytest.fixture
def ws(tmp_path) -> Path:
    (tmp_path / "file").write_text("not a directory\n")
    return tmp_path


def cases(ws: Path) -> list[list]:
    f, missing = ws / "file", ws / "missing"
    train = ["train-agent", "--episodes", "2", "--no-progress"]
    fit = ["fit-rnn", "--dataset", "d", "--store", ws / "store", "--no-progress"]
    collect = ["collect", "--policy", "rule", "--episodes", "2", "--dataset", "d", "--no-progress"]
    return [
        [*train, "--run-dir", f], [*train, "--run-dir", f / "sub"],
        [*train, "--run-dir", ws / "r", "--seed", "-1"],
        [*train, "--run-dir", ws / "r", "--num-seeds", "10000000"],
        [*train, "--run-dir", ws / "r", "--dynamic-penalty", "inf"],
        [*train, "--run-dir", ws / "r", "--dynamic-penalty", "nan"],
        [*train, "--run-dir", ws / "r", "--safety", "both"],
        [*train, "--run-dir", ws / "r", "--safety", "both", "--predictor", missing],
        [*train, "--run-dir", ws / "r", "--safety", "both", "--predictor", f],
        [*train, "--run-dir", ws / "r", "--resume", "--episodes", "0"],
        ["evaluate", "--agent", f, "--episodes", "5"], ["evaluate", "--agent", missing, "--episodes", "5"],
        ["evaluate", "--policy", "rule", "--episodes", "5", "--out", f],
        ["evaluate", "--policy", "rule", "--episodes", "5", "--seed", "-3", "--out", ws / "e"],
        ["evaluate", "--policy", "rule", "--episodes", "5", "--traffic", "5,-1", "--out", ws / "e"],
        [*collect, "--agent", f, "--policy", "agent", "--store", ws / "s"], [*collect, "--store", f],
        [*collect, "--store", f / "deeper"], [*collect, "--seed", "-1", "--store", ws / "s"],
        [*collect, "--epsilon", "nan", "--store", ws / "s"],
        [*collect, "--epsilon", "2", "--store", ws / "s"],
        ["collect", "--policy", "rule", "--episodes", "2", "--dataset", "d\n", "--store", ws / "s"],
        ["collect", "--policy", "rule", "--episodes", "2", "--dataset", "../x", "--store", ws / "s"],
        ["collect", "--policy", "rule", "--episodes", "2", "--dataset", "d", "--parent", "e@v1",
         "--store", ws / "s"],
        ["collect", "--policy", "rule", "--episodes", "2", "--dataset", "d", "--parent", "d@v9",
         "--store", ws / "s"],
        ["datasets", "list", "--store", f], ["datasets", "show", "d", "--store", f],
        ["datasets", "show", "d@v0", "--store", ws / "s"],
        ["datasets", "validate", "x@1", "--store", ws / "s"],
        ["datasets", "export-mcap", "d", "--out", ws, "--store", ws / "s"],
        ["datasets", "export-mcap", "d", "--out", missing / "x.mcap", "--store", ws / "s"],
        ["datasets", "import-mcap", missing, "--dataset", "d", "--store", ws / "s"],
        ["datasets", "import-mcap", f, "--dataset", "d", "--store", ws / "s"],
        ["datasets", "diff", "a", "b", "--store", ws / "s"],
        ["datasets", "episodes", "d", "--store", f], ["datasets", "card", "d@v0", "--store", ws / "s"],
        ["datasets", "filter", "d", "--where", "collision", "--store", ws / "s"],
        ["datasets", "filter", "d", "--where", "collision", "--as", "../x", "--store", ws / "s"],
        ["datasets", "split", "d", "--fractions", "0.5,nan", "--store", ws / "s"],
        ["datasets", "split", "d", "--fractions", "1", "--store", ws / "s"],
        ["datasets", "merge", "a", "b", "--as", "c", "--store", ws / "s"],
        ["datasets", "compact", "d", "--target-mb", "nan", "--store", ws / "s"],
        [*fit, "--run-dir", ws / "p", "--memory-mb", "1"],
        [*fit, "--run-dir", ws / "p", "--memory-mb", "nan"],
        [*fit, "--run-dir", f], [*fit, "--run-dir", ws / "p", "--seed", "-1"],
        [*fit, "--run-dir", ws / "p", "--accelerator", "foo"],
        [*fit, "--run-dir", ws / "p", "--accelerator", "gpu"],
        [*fit, "--run-dir", ws / "p", "--lr", "inf"], [*fit, "--run-dir", ws / "p", "--lr", "-1"],
        [*fit, "--run-dir", ws / "p", "--hidden", "10000000"],
        [*fit, "--run-dir", ws / "p", "--history", "999"],
        [*fit, "--run-dir", ws / "p", "--init-from", f],
        ["predictor-report", "--predictor", missing, "--dataset", "d", "--store", ws / "s", "--out",
         ws / "o"],
        ["predictor-report", "--predictor", f, "--dataset", "d", "--store", ws / "s", "--out", f],
        ["reproduce", "--out", f], ["reproduce", "--out", f / "x"], ["reproduce", "--episodes", "0"],
        ["iterate", "--run-dir", f], ["iterate", "--run-dir", ws / "it", "--from-predictor", missing],
        ["iterate", "--run-dir", ws / "it", "--replay-fraction", "inf"],
        ["iterate", "--run-dir", ws / "it", "--seed", "-1"],
        ["simulate", "--seed", "-1"], ["simulate", "--episodes", "inf"], ["frobnicate"],
    ]


N_CASES = len(cases(Path("/placeholder")))



@pytest.mark.parametrize("i", range(N_CASES))
def test_bad_input_is_one_line_and_nothing_is_created(ws, capsys, i):
    assert_refused(capsys, cases(ws)[i], ws)


FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(ident=st.text(min_size=0, max_size=40))
def test_any_dataset_id_is_refused_or_resolved_in_one_line(tmp_path, capsys, ident):
    if ident.startswith("-"):
        ident = "x" + ident
    assert_refused(capsys, ["datasets", "show", ident, "--store", tmp_path / "s"], tmp_path)


@FUZZ
@given(value=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12)))
def test_any_number_for_lr_is_refused_in_one_line_when_it_cannot_work(tmp_path, capsys, value):
    text = repr(value) if isinstance(value, float) else value
    if text.startswith("-") and not text[1:2].isdigit():
        text = "x" + text
    # with no dataset every fit is refused; what matters is that a bad number is named first
    assert_refused(capsys, ["fit-rnn", "--dataset", "d", "--store", tmp_path / "s", "--run-dir",
                            tmp_path / "p", "--lr", text], tmp_path)
    _, _, err = run(capsys, ["fit-rnn", "--dataset", "d", "--store", tmp_path / "s", "--run-dir",
                             tmp_path / "p", "--lr", text])
    try:
        ok = 0 < float(text) <= 1  # learning rates are in (0, 1]
    except ValueError:
        ok = False
    assert ("lr must be" in err or "--lr" in err) == (not ok), (text, err)


@FUZZ
@given(name=st.text(alphabet=st.characters(blacklist_categories=["Cs"]), min_size=1, max_size=30))
@example(name="/absolute").via("a drawn name that once escaped tmp_path")
@example(name=".").via("the file itself")
def test_any_path_for_a_run_dir_stays_inside_or_is_refused(tmp_path, capsys, name):
    name = name.replace("\x00", "").lstrip("/")  # a leading "/" would make the target absolute, outside
    if not name or name.startswith("-"):
        name = "x" + name
    target = tmp_path / "file" / name
    assert target.is_relative_to(tmp_path / "file"), target  # "." names the file itself: refused too
    (tmp_path / "file").write_text("x")
    assert_refused(capsys, ["reproduce", "--out", target], tmp_path)
