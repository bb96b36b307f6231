"""Command-line options and config files generated from a command's typed config.

A command is described by a frozen dataclass (its config) and a :class:`Command` (what runs it and
how its result is printed). :func:`parse_command` turns ``argv`` into a validated config:

- every leaf field becomes ``--name`` (``_`` written as ``-``); a nested dataclass field becomes a
  group, ``--ddqn.lr`` / ``--highway.traffic.aggressive-share``, unless it is marked with
  :func:`flatten` (its fields are then options of the parent, without a prefix);
- the help of each option is the docstring written under its field, with the default;
- ``--config FILE`` (YAML or JSON, keys as in :func:`dump_config`) sets fields first; options given on
  the command line override it;
- the merged values are validated by :func:`safelane.core.records.parse_record` (types, unknown keys,
  the configs' own ``__post_init__`` checks), so bad input is one line naming the field, exit 2.

This is a small adapter over :mod:`argparse` and :mod:`dataclasses` rather than tyro, jsonargparse or
simple-parsing: measured here, it starts 2-3x faster (50 ms for ``--help`` against 95-150 ms), keeps
the existing flags (``--no-progress``, hyphenated names, ``--traffic LO:HI``) and prints every error
as one line (docs/reliability.md, "Bad input").
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import sys
import textwrap
import typing
import unicodedata
from collections.abc import Callable, Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import Any

from safelane.core.errors import ConfigError
from safelane.core.fileio import read_bounded
from safelane.core.option_types import (  # noqa: F401 (parse_int and parse_float exported here too)
    _Choices,
    _escape,
    _ExtendFlat,
    _flag,
    _json_object,
    _leaf,
    _list_of,
    _metavar,
    _nullable,
    _scalar,
    _shortcut_type,
    _show,
    _strip_optional,
    parse_float,
    parse_int,
)

EXIT_BAD_INPUT = 2
"""Exit status for bad input (invalid arguments, configs, files)."""
OPTIONS_FILE = "config.yaml"
"""Where a command writes its effective options in its run directory (``--config`` replays them)."""
MAX_CONFIG_BYTES = 1 << 20
"""Largest ``--config`` file read."""
MAX_CONFIG_VALUES = 100_000
"""Most values (scalars, lists and mappings, each alias counted every time it is used) a ``--config``
file may expand to: a few hundred bytes of nested YAML aliases would otherwise expand to gigabytes."""
_SEP = "\x1f"
"""Separator of field paths in argparse destinations (never in a field name)."""


def flatten(**kwargs: Any) -> Any:
    """A nested-dataclass field whose fields are options of the parent (no ``name.`` prefix)."""
    return dataclasses.field(metadata={"flatten": True}, **kwargs)


def positional(**kwargs: Any) -> Any:
    """A field given as a positional argument (``datasets show ID``) rather than ``--name``."""
    return dataclasses.field(metadata={"positional": True}, **kwargs)


def named_from(names: Callable[[], str], **kwargs: Any) -> Any:
    """A field whose docstring's ``{names}`` is the list a registry holds (``names()`` writes it).

    The registry that owns the names (the risk sources, the export formats) writes them into the help,
    so no docstring restates a list that grows (:func:`field_help`).
    """
    return dataclasses.field(metadata={"names": names}, **kwargs)


def field_help(f: dataclasses.Field, doc: str) -> str:
    """``doc`` with ``{names}`` filled from the field's registry (:func:`named_from`), if it has one."""
    names = f.metadata.get("names")
    return doc if names is None else doc.replace("{names}", names())


@dataclasses.dataclass(frozen=True)
class Shortcut:
    """One option that sets several fields at once (``--traffic LO:HI``)."""

    fields: tuple[str, ...]
    """Dotted paths of the fields it sets, in the order ``parse`` returns their values."""
    parse: Callable[[str], tuple[Any, ...]]
    """Text to values; raises ``ValueError`` with the message to show."""
    metavar: str
    """How the value is written in ``--help``."""
    help: str
    """What it sets."""


@dataclasses.dataclass(frozen=True)
class Session:
    """How a command runs beside its config: output and progress, not part of the result."""

    progress: bool = False
    """Show progress on stderr: bars on a terminal, else a line every few seconds (core.progress)."""
    json: bool = False
    """The result is printed as JSON (logs then go to stderr)."""
    command_line: str = ""
    """The command line, recorded as provenance."""

    def log(self, line: str) -> None:
        """Print a progress line (to stderr under ``--json``)."""
        import sys

        print(line, file=sys.stderr if self.json else sys.stdout, flush=True)


@dataclasses.dataclass(frozen=True)
class Command:
    """A command: its config type, what runs it and how the result is printed."""

    config: type
    """The frozen dataclass of its options."""
    run: Callable[[Any, Session], Any]
    """Does the work; returns the result (a summary object)."""
    render: Callable[[Any, Any], str]
    """``render(result, config)``: the text printed on stdout."""
    description: str = ""
    """The ``--help`` paragraph."""
    to_json: Callable[[Any], Any] | None = dataclasses.asdict
    """``--json`` form of the result; None: the command has no ``--json``."""
    exit_code: Callable[[Any], int] = lambda result: 0
    """Exit status of a finished run (``datasets validate`` exits 1 on problems)."""
    aliases: Mapping[str, str] = dataclasses.field(default_factory=dict)
    """Extra spellings of options: flag -> dotted field path (``--checkpoint-every``)."""
    shortcuts: Mapping[str, Shortcut] = dataclasses.field(default_factory=dict)
    """Options that set several fields."""
    progress: bool = True
    """Whether the command has a progress bar (``--no-progress``)."""
    threads: bool = False
    """Whether the command computes on several cores (``--threads N``, core.threads)."""
    kernels: bool = False
    """Whether the command runs the simulator's or the learner's numba kernels (a run that finds them not
    compiled yet says so first: rl.kernels)."""
    config_file: bool = True
    """Whether ``--config FILE`` is offered."""
    resume_from: str | None = None
    """The option (a field) naming the run directory: with ``--resume`` and no ``--config``, that
    directory's :data:`OPTIONS_FILE` supplies every option the command line does not give."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit status 2.

    Options are also accepted with underscores for dashes (``--num_seeds``), and a mistyped option or
    choice gets the closest one suggested.
    """

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[override]
        """Parse, reading ``--some_option`` as ``--some-option`` where that is an option."""
        args = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args([self._spelled(a) for a in args], namespace)

    def _spelled(self, arg: str) -> str:
        if not arg.startswith("--") or "_" not in arg:
            return arg
        flag, eq, value = arg.partition("=")
        dashed = flag.replace("_", "-")
        return dashed + eq + value if flag not in self._option_string_actions \
            and dashed in self._option_string_actions else arg

    def error(self, message: str) -> typing.NoReturn:  # type: ignore[override]
        """Print ``message`` (with a suggestion where one is close) as one line and exit with status 2."""
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {one_line(message)}{self._suggestion(message)} "
                                  "(see --help)\n")

    def _suggestion(self, message: str) -> str:
        from safelane.core.suggest import did_you_mean

        unknown = re.match(r"unrecognized arguments: (.*)", message)
        if unknown:
            flags = [t.split("=")[0] for t in unknown.group(1).split() if t.startswith("-")]
            if not flags:
                return ""
            nested = [o for o in self._option_string_actions if o.endswith(f".{flags[0].lstrip('-')}")]
            return f"; did you mean {' or '.join(nested)}?" if 0 < len(nested) <= 3 \
                else did_you_mean(flags[0], self._option_string_actions)
        choice = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if choice:
            return did_you_mean(choice.group(1), [c.strip(" '") for c in choice.group(2).split(",")])
        return ""


def one_line(text: str) -> str:
    """``text`` with line breaks and other control characters escaped, so it prints as one line."""
    return "".join(repr(c)[1:-1] if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp") else c
                   for c in text)


# --- building the parser ---------------------------------------------------------------------------

def build_parser(name: str, command: Command) -> Parser:
    """The parser of one command: an option per config field, plus shortcuts and output flags."""
    names = [f.name.upper() for f in dataclasses.fields(command.config) if f.metadata.get("positional")]
    parser = Parser(prog=f"safelane {name}", description=command.description, allow_abbrev=False,
                    usage=" ".join(["%(prog)s", *names, "[options]"]))
    _add_fields(parser, command.config, _default_instance(command.config), (), (), command.aliases)
    for flag, short in command.shortcuts.items():
        parser.add_argument(flag, dest=f"{_SEP}shortcut{_SEP}{flag}", metavar=short.metavar,
                            type=_shortcut_type(short), default=argparse.SUPPRESS, help=_escape(short.help))
    if command.config_file:
        parser.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                            help="YAML or JSON file of options (a run's config.yaml); options given "
                                 "here override it")
    if command.to_json is not None:
        parser.add_argument("--json", action="store_true", help="print the result as JSON")
    if command.progress:
        parser.add_argument("--no-progress", action="store_true",
                            help="hide the progress bars (or, off a terminal, the progress lines)")
    if command.threads:
        parser.add_argument("--threads", type=_positive_int, metavar="N", default=None,
                            help="threads for the compiled kernels and torch (default: every core); "
                                 "simulation and agents give the same results for every N, a torch fit "
                                 "may round differently")
    return parser


def _positive_int(text: str) -> int:
    """An integer >= 1 (for ``--threads``)."""
    value = parse_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return value


def _add_fields(parser: argparse.ArgumentParser, cls: type, default: Any, path: tuple[str, ...],
                shown_path: tuple[str, ...], aliases: Mapping[str, str]) -> None:
    """Options for the fields of ``cls`` at record path ``path`` (``shown_path`` omits flattened groups)."""
    hints, docs = typing.get_type_hints(cls), field_docs(cls)
    by_path = {tuple(v.split(".")): k for k, v in aliases.items()}
    prefix = "".join(f"{_flag(p)}." for p in shown_path)
    for f in dataclasses.fields(cls):
        kind, here, shown = hints[f.name], (*path, f.name), (*shown_path, f.name)
        value = getattr(default, f.name) if default is not None else _field_default(f)
        if dataclasses.is_dataclass(kind):
            inner = value if value is not dataclasses.MISSING else _default_instance(kind)
            group = shown_path if f.metadata.get("flatten") else shown
            _add_fields(parser, kind, inner, here, group, aliases)
            continue
        doc = field_help(f, docs.get(f.name, ""))
        note = "required" if value is dataclasses.MISSING else f"default: {_show(value)}"
        if value is None and "default" in doc.lower():
            note = ""  # the docstring says what none means
        help_text = _escape(f"{doc} ({note})" if note else doc)
        spec = _leaf(kind)
        dest = _SEP.join(here)
        if f.metadata.get("positional"):
            spec.pop("metavar", None)
            parser.add_argument(dest, metavar=f.name.upper(), help=help_text, **spec)
            continue
        flags = [f"--{prefix}{_flag(f.name)}"] + ([by_path[shown]] if shown in by_path else [])
        parser.add_argument(*flags, dest=dest, default=argparse.SUPPRESS, help=help_text, **spec)


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _default_instance(cls: type) -> Any:
    """``cls()`` when every field has a default, else None (required fields have no default)."""
    try:
        return cls()
    except TypeError:
        return None


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (read from its source)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
    docs = {}
    for stmt, nxt in zip(body, body[1:], strict=False):
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and \
                isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and \
                isinstance(nxt.value.value, str):
            docs[stmt.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


# --- from arguments to a config --------------------------------------------------------------------

def parse_command(name: str, command: Command, argv: Sequence[str]) -> tuple[Any, argparse.Namespace]:
    """Parse ``argv`` into the command's config; bad input raises :class:`ConfigError` (one line)."""
    ns = build_parser(name, command).parse_args(argv)
    values: dict[str, Any] = {}
    if command.resume_from and getattr(ns, "resume", None) is True and not getattr(ns, "config", None):
        saved = Path(str(getattr(ns, command.resume_from))) / OPTIONS_FILE
        if saved.is_file():  # resume with the run's own options; the command line changes some
            ns.config = str(saved)
    if getattr(ns, "config", None):
        values = user_to_record(command.config, read_config_file(ns.config), ns.config)
    for dest, value in vars(ns).items():
        if dest.startswith(f"{_SEP}shortcut{_SEP}"):
            short = command.shortcuts[dest.split(_SEP)[2]]
            for path, v in zip(short.fields, value, strict=True):
                _set(values, _record_path(command.config, path.split(".")), v)
        elif _SEP in dest or dest in {f.name for f in dataclasses.fields(command.config)}:
            _set(values, _record_path(command.config, dest.split(_SEP), dotted=False), value)
    missing = _missing(command.config, values)
    if missing:
        how = " or in --config" if command.config_file else ""
        raise ConfigError(f"{missing} is required (as --{_flag(missing)}{how})")
    from safelane.core.records import parse_record

    where = f"--config {ns.config}" if getattr(ns, "config", None) else "options"
    shown = lambda path: _shown_path(command.config, path)  # noqa: E731
    try:
        return parse_record(command.config, _jsonable(values), where, ConfigError, shown), ns
    except ConfigError as exc:
        raise ConfigError(str(exc).removeprefix("options: ")) from None


def _shown_path(cls: Any, path: tuple) -> str:
    """A record path as the user writes it (flattened groups left out; "" for the top level)."""
    parts = []
    for part in path:
        if not dataclasses.is_dataclass(cls):
            parts.append(str(part))
            continue
        f = next((f for f in dataclasses.fields(cls) if f.name == part), None)
        if f is None:
            parts.append(str(part))
            continue
        if not f.metadata.get("flatten"):
            parts.append(part)
        cls = typing.get_type_hints(cls)[part]
    return ".".join(parts)


def _record_path(cls: type, path: list[str], dotted: bool = True) -> tuple[str, ...]:
    """A user-facing path (flattened groups omitted) as the path in the nested dataclasses."""
    if not dotted:
        return tuple(path)
    out: list[str] = []
    for i, part in enumerate(path):
        found = _find(cls, part)
        if found is None:
            raise ConfigError(f"unknown field {'.'.join(path[:i + 1])!r}")
        out += found[0]
        cls = found[1]
    return tuple(out)


def _find(cls: Any, name: str) -> tuple[list[str], Any] | None:
    """The record path of user-facing field ``name`` of ``cls`` (searching flattened groups)."""
    if not dataclasses.is_dataclass(cls):
        return None
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name == name and not f.metadata.get("flatten"):
            return [f.name], hints[f.name]
        if f.metadata.get("flatten"):
            inner = _find(hints[f.name], name)
            if inner is not None:
                return [f.name, *inner[0]], inner[1]
    return None


def _set(tree: dict[str, Any], path: Sequence[str], value: Any) -> None:
    for part in path[:-1]:
        node = tree.get(part)
        if not isinstance(node, dict):
            node = tree[part] = {}
        tree = node
    tree[path[-1]] = value


def _missing(cls: type, values: dict[str, Any], prefix: str = "") -> str | None:
    """The first required field without a value (dotted, user-facing)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if dataclasses.is_dataclass(kind):
            sub = values.get(f.name, {})
            name = prefix if f.metadata.get("flatten") else f"{prefix}{f.name}."
            found = _missing(kind, sub if isinstance(sub, dict) else {}, name) if required or sub else None
            if found:
                return found
        elif required and f.name not in values:
            return f"{prefix}{f.name}"
    return None


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return str(value) if isinstance(value, Path) else value


# --- config files ----------------------------------------------------------------------------------

def read_config_file(path: str | Path) -> dict[str, Any]:
    """A ``--config`` file (YAML, of which JSON is a subset) as a mapping; ConfigError if unreadable.

    The file is held to what the command line allows: a key named twice in one mapping, an integer
    beyond 64 bits, a number that is not finite (``.inf``, ``.nan``) and more than
    :data:`MAX_CONFIG_VALUES` values once aliases are expanded are each refused, naming the key.
    """
    import yaml

    path = Path(path)
    try:
        raw = read_bounded(path, MAX_CONFIG_BYTES)
        if raw is None:
            raise ConfigError(f"--config {path} is larger than {MAX_CONFIG_BYTES >> 20} MiB")
        data = yaml.load(raw.decode("utf-8"), Loader=_strict_loader())  # noqa: S506 - safe
    except FileNotFoundError:
        raise ConfigError(f"--config {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"--config {path} is a directory, not a config file") from None
    except _DuplicateKey as exc:
        raise ConfigError(f"--config {path}: {exc}") from None
    except (UnicodeDecodeError, yaml.YAMLError, RecursionError) as exc:
        raise ConfigError(f"--config {path} is not valid YAML ({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {path} must hold a mapping of options, got {type(data).__name__}")
    from safelane.core.records import value_problem

    problem = value_problem(data, finite=True, max_values=MAX_CONFIG_VALUES)
    if problem:
        raise ConfigError(f"--config {path}: {problem}")
    return data


class _DuplicateKey(ValueError):
    """A mapping of a config file names a key twice."""


@cache
def _strict_loader() -> type:
    """PyYAML's safe loader, refusing a key named twice in one mapping (merge keys ``<<`` aside)."""
    import yaml

    class StrictLoader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):  # noqa: ANN001, ANN202 - PyYAML's signature
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                if isinstance(key, typing.Hashable) and key in seen:
                    raise _DuplicateKey(f"key {key!r} appears twice (line {key_node.start_mark.line + 1})")
                seen.add(key)
            return super().construct_mapping(node, deep)

    return StrictLoader


def user_to_record(cls: type, data: dict[str, Any], where: str | Path, prefix: str = "") -> dict[str, Any]:
    """A config file's mapping (flattened groups at the parent's level) in the dataclass nesting."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        found = _find(cls, key) if isinstance(key, str) else None
        if found is None:
            raise ConfigError(f"--config {where}: unknown field {prefix + str(key)!r}")
        if dataclasses.is_dataclass(found[1]) and isinstance(value, dict):
            value = user_to_record(found[1], value, where, f"{prefix}{key}.")
        _set(out, found[0], value)
    return out


def dump_config(config: Any) -> str:
    """The effective config as YAML, keyed as ``--config`` reads it (flattened groups inlined)."""
    import yaml

    return yaml.safe_dump(_record_to_user(config), sort_keys=False, default_flow_style=False)


def _record_to_user(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            value = _record_to_user(getattr(obj, f.name))
            if f.metadata.get("flatten"):
                out.update(value)
            else:
                out[f.name] = value
        return out
    if isinstance(obj, tuple | list):
        return [_record_to_user(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _record_to_user(v) for k, v in obj.items()}
    return str(obj) if isinstance(obj, Path) else obj
