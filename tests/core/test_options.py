"""The options adapter: typed configs to command-line options and config files, and back."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest
import yaml

from safelane.core.errors import ConfigError
from safelane.core.options import Command, Shortcut, build_parser, dump_config, flatten, parse_command


@dataclass(frozen=True)
class Inner:
    """A nested group."""

    rate_per_s: float = 0.5
    """How often."""
    names: tuple[str, ...] = ("a", "b")
    """Some names."""

    def __post_init__(self) -> None:
        if not 0 <= self.rate_per_s <= 1:
            raise ConfigError(f"rate_per_s must be in [0, 1], got {self.rate_per_s}")


@dataclass(frozen=True)
class Run:
    """The flattened part."""

    episodes: int = 10
    """Episodes to run."""
    mode: Literal["fast", "slow"] = "fast"
    """How to run."""
    inner: Inner = field(default_factory=Inner)
    """The group."""


@dataclass(frozen=True)
class Opts:
    """Top-level options."""

    out: Path
    """Where to write."""
    resume: bool = False
    """Continue."""
    limit: int | None = None
    """A cap; none means no cap."""
    run: Run = flatten(default_factory=Run)
    """The run."""


def _parse_range(text: str) -> tuple[int, int]:
    lo, hi = text.split(":")
    return int(lo), int(hi)


COMMAND = Command(config=Opts, run=lambda o, s: o, render=lambda r, o: "",
                  aliases={"--n": "episodes"},
                  shortcuts={"--both": Shortcut(("episodes", "limit"), _parse_range, "A:B", "sets two")})


def parse(*argv):
    return parse_command("t", COMMAND, [str(a) for a in argv])[0]


def test_flags_come_from_fields_with_nesting_flattening_and_types():
    o = parse("--out", "x", "--episodes", "3", "--mode", "slow", "--inner.rate-per-s", "0.25",
              "--inner.names", "p,q", "--resume", "--limit", "7")
    assert o == Opts(Path("x"), True, 7, Run(3, "slow", Inner(0.25, ("p", "q"))))
    assert parse("--out", "x", "--limit", "none").limit is None
    assert parse("--out", "x", "--inner.names", "p", "--inner.names", "q").run.inner.names == ("p", "q")


def test_aliases_and_shortcuts_set_the_fields_they_name():
    assert parse("--out", "x", "--n", "4").run.episodes == 4
    o = parse("--out", "x", "--both", "5:9")
    assert (o.run.episodes, o.limit) == (5, 9)


def test_help_shows_every_field_with_its_docstring_and_default():
    text = build_parser("t", COMMAND).format_help()
    for flag, doc in (("--out", "Where to write. (required)"),
                      ("--episodes", "Episodes to run. (default: 10)"),
                      ("--inner.rate-per-s", "How often. (default: 0.5)"),
                      ("--resume, --no-resume", "Continue."), ("--limit", "A cap; none means no cap.")):
        assert flag in text and doc in " ".join(text.split()), (flag, text)


@pytest.mark.parametrize("argv, message", [
    (("--episodes", "3"), "out is required"),
    (("--out", "x", "--inner.rate-per-s", "2"), "inner.rate_per_s must be in [0, 1], got 2.0"),
])
def test_invalid_values_are_one_config_error_naming_the_field(argv, message):
    with pytest.raises(ConfigError) as info:
        parse(*argv)
    assert message in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("argv", [("--out", "x", "--episodes", "three"), ("--out", "x", "--mode", "medium"),
                                  ("--out", "x", "--inner.rate-per-s", "nan"), ("--out", "x", "--bogus", "1"),
                                  ("--out", "x", "--epi", "3")])
def test_unparsable_options_exit_2_with_one_line(argv, capsys):
    with pytest.raises(SystemExit) as info:
        parse(*argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("safelane t: error:")


def test_config_file_round_trips_and_the_command_line_overrides_it(tmp_path):
    first = parse("--out", "x", "--episodes", "3", "--inner.names", "z")
    path = tmp_path / "config.yaml"
    path.write_text(dump_config(first))
    assert yaml.safe_load(path.read_text())["episodes"] == 3  # flattened groups are inlined
    assert parse("--config", path) == first
    again = parse("--config", path, "--episodes", "8", "--out", "y")
    assert again == dataclasses.replace(first, out=Path("y"), run=dataclasses.replace(first.run, episodes=8))


@pytest.mark.parametrize("text, message", [
    ("episodes: 3\nbogus: 1\nout: x\n", "unknown field 'bogus'"),
    ("inner: {rate_per_s: 0.1, extra: 2}\nout: x\n", "unknown field 'inner.extra'"),
    ("episodes: three\nout: x\n", "episodes"),
    ("- a list\n", "must hold a mapping"),
    ("{unclosed: [\n", "not valid YAML"),
])
def test_a_bad_config_file_is_one_config_error(tmp_path, text, message):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
        parse("--config", path)


def test_a_missing_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        parse("--config", tmp_path / "none.yaml")
