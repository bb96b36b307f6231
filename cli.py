"""The safelane command line: ``python cli.py COMMAND ...`` or the ``safelane`` console script.

A dispatch table: parse (options generated from each command's typed config), run, render, exit
code. Each command lives in one module that exposes ``COMMAND`` (or, for the ``datasets`` actions,
one constant per action); this file imports it only when that command runs, so ``--help`` and the
``datasets`` actions start without torch, Lightning or the simulator.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("safelane.training.simulate:COMMAND",
                 "roll a scripted policy out and summarise collisions per traffic density"),
    "train-agent": ("safelane.training.train_agent:COMMAND",
                    "train DDQN agents: no safety, the handcrafted module, or both modules"),
    "evaluate": ("safelane.training.evaluate:COMMAND",
                 "collision rates per traffic density for trained agents or the rule baseline"),
    "collect": ("safelane.training.collect:COMMAND",
                "roll a policy out and publish the rollouts as a new dataset version"),
    "fit-rnn": ("safelane.training.fit_rnn:COMMAND",
                "train the LSTM/GRU k-step state predictor on a dataset version and freeze it"),
    "record": ("safelane.training.record:COMMAND",
               "videos (MP4/GIF) of greedy episodes of a trained agent or the rule baseline"),
    "predictor-report": ("safelane.training.predictor_report:COMMAND",
                         "score a frozen predictor on any dataset version"),
    "export-predictor": ("safelane.training.export_predictor:COMMAND",
                         "a frozen predictor as one ONNX file that runs without torch"),
    "shield-report": ("safelane.training.shield_report:COMMAND",
                      "what each risk source buys behind the shield: the paired dose-response curve"),
    "reproduce": ("safelane.training.reproduce:COMMAND",
                  "the paper end to end: baseline, data, predictor, three variants, evaluation"),
    "iterate": ("safelane.training.iterate:COMMAND",
                "iterative retraining: the predictor keeps learning as the safe agent does"),
    "datasets list": ("safelane.training.datasets_commands:LIST",
                      "one version id per line, with rows and date"),
    "datasets show": ("safelane.training.datasets_commands:SHOW",
                      "rows, episodes, size, parents, provenance, statistics"),
    "datasets validate": ("safelane.training.datasets_commands:VALIDATE",
                          "recompute hashes, check schema, rows and episodes"),
    "datasets diff": ("safelane.training.datasets_commands:DIFF", "compare two versions"),
    "datasets export-mcap": ("safelane.training.datasets_commands:EXPORT_MCAP",
                             "write episodes as MCAP for Foxglove (steps + 3D scene)"),
    "datasets export": ("safelane.training.datasets_commands:EXPORT",
                        "write a version as a Minari dataset or D4RL-style HDF5"),
    "datasets import-mcap": ("safelane.training.datasets_commands:IMPORT_MCAP",
                             "read an MCAP step channel back into a new version"),
    "datasets push": ("safelane.training.datasets_commands:PUSH",
                      "copy a version and its ancestors to another store (directory or s3://)"),
    "datasets pull": ("safelane.training.datasets_commands:PULL",
                      "copy a version and its ancestors from another store"),
    "datasets gc": ("safelane.training.datasets_commands:GC",
                    "remove unreferenced data files older than a grace period"),
    "datasets episodes": ("safelane.training.lifecycle_commands:EPISODES",
                          "the episode index: one row per episode, optionally filtered"),
    "datasets filter": ("safelane.training.lifecycle_commands:FILTER",
                        "publish the episodes a predicate keeps as a new version"),
    "datasets split": ("safelane.training.lifecycle_commands:SPLIT",
                       "split a version by episode into -train, -val, -test datasets"),
    "datasets merge": ("safelane.training.lifecycle_commands:MERGE",
                       "publish two versions' episodes as one new version"),
    "datasets compact": ("safelane.training.lifecycle_commands:COMPACT",
                         "rewrite a version's episodes into files of a target size"),
    "datasets card": ("safelane.training.lifecycle_commands:CARD",
                      "write a version's dataset card and Croissant metadata again"),
}
"""Command name -> (``module:attribute`` of its :class:`~safelane.core.options.Command`, one-line help)."""

EXIT_BAD_INPUT = 2
"""Exit status for bad input (invalid arguments, configs, files)."""
EXIT_CLOSED_PIPE = 141
"""Exit status when stdout's reader went away (128 + SIGPIPE, what a shell reports for Unix tools)."""


def _usage(group: str = "") -> str:
    names = [n for n in COMMANDS if n.startswith(group)]
    width = max(len(n) for n in names) - len(group)
    lines = [f"usage: safelane {group}{'ACTION' if group else 'COMMAND'} [options]", "",
             "Safe deep RL for highway driving (Baheri et al.)." if not group else
             "Inspect, validate, export and import versions of the rollout store.", "",
             "actions:" if group else "commands:"]
    shown: set[str] = set()
    for name in names:
        short = name[len(group):]
        if not group and short.startswith("datasets "):
            if "datasets" not in shown:
                shown.add("datasets")
                actions = [n.split()[1] for n in COMMANDS if n.startswith("datasets ")]
                lines.append(f"  {'datasets':<{width}}  {', '.join(actions[:-1])} and {actions[-1]} "
                             "dataset versions ('safelane datasets --help')")
            continue
        lines.append(f"  {short:<{width}}  {COMMANDS[name][1]}")
    lines += ["", f"Run 'safelane {group}{'ACTION' if group else 'COMMAND'} --help' for its options."
              + ("" if group else " 'safelane --version' prints the version.")]
    return "\n".join(lines)


def _select(argv: list[str]) -> tuple[str | None, list[str], int]:
    """The command named by ``argv``, the rest of ``argv``, and the status when there is none."""
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return None, [], 0 if argv else EXIT_BAD_INPUT
    if argv[0] in ("-V", "--version"):
        print(f"safelane {version()}")
        return None, [], 0
    name, rest = argv[0].replace("_", "-"), argv[1:]
    if name == "datasets":
        if not rest or rest[0] in ("-h", "--help"):
            print(_usage("datasets "))
            return None, [], 0 if rest else EXIT_BAD_INPUT
        name, rest = f"datasets {rest[0].replace('_', '-')}", rest[1:]
    if name not in COMMANDS:
        from safelane.core.suggest import did_you_mean

        group = "datasets " if name.startswith("datasets ") else ""
        names = sorted({n[len(group):].split()[0] for n in COMMANDS if n.startswith(group)})
        typed = name[len(group):]
        print(f"safelane: error: unknown {'action' if group else 'command'} {typed!r}"
              f"{did_you_mean(typed, names)} (choose from {', '.join(names)})", file=sys.stderr)
        return None, [], EXIT_BAD_INPUT
    return name, rest, 0


def version() -> str:
    """The installed distribution's version (``unknown`` when run from a checkout that is not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("safelane")
    except PackageNotFoundError:
        return "unknown"


def _load(name: str):
    from importlib import import_module

    module, attribute = COMMANDS[name][0].split(":")
    return getattr(import_module(module), attribute)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        name, rest, status = _select(argv)
        if name is None:
            return status
        return _stuck_exit(_run(name, _load(name), rest, argv))
    except SystemExit as exc:  # argparse: --help (0) or a bad option (2, already printed)
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    except BrokenPipeError:  # the reader went away (``| head``): end quietly, as Unix tools do
        return _closed_pipe()
    except KeyboardInterrupt:  # while the command's modules load
        print(f"safelane: interrupted{f' ({argv[0]})' if argv else ''}", file=sys.stderr)
        return 130


def _stuck_exit(code: int) -> int:
    """``code``; or end the process with it now if an object-store call outlived its deadline."""
    objectstore = sys.modules.get("safelane.datasets.objectstore")
    if objectstore is not None:
        objectstore.exit_if_stuck(code)
    return code


def _closed_pipe() -> int:
    """Point stdout at /dev/null (so the exit's flush cannot fail again); the status of SIGPIPE."""
    import os

    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_CLOSED_PIPE


def _run(name: str, command, rest: list[str], argv: list[str]) -> int:
    from safelane.core.errors import Interrupted, SafelaneError
    from safelane.core.options import Session, parse_command

    try:
        config, ns = parse_command(name, command, rest)
        as_json = bool(getattr(ns, "json", False))
        threads = getattr(ns, "threads", None)
        if threads is not None:
            from safelane.core.threads import apply_threads

            apply_threads(threads)
        session = Session(progress=not (getattr(ns, "no_progress", True) or as_json),
                          json=as_json, command_line=" ".join(["safelane", *argv]))
        if command.kernels and session.progress:
            from safelane.rl.kernels import COMPILE_NOTICE, kernels_cached

            if not kernels_cached():
                print(f"safelane {name}: {COMPILE_NOTICE}", file=sys.stderr)
        result = command.run(config, session)
        _print(command, result, config, as_json)
        return command.exit_code(result)
    except SafelaneError as exc:
        return _refuse(name, str(exc))
    except BrokenPipeError:
        raise
    except OSError as exc:  # the file system refused (a path that cannot be read or written)
        return _refuse(name, f"{exc.strerror or exc}{f': {exc.filename}' if exc.filename else ''}")
    except MemoryError:
        return _refuse(name, "out of memory (ask for a smaller run)")
    except KeyboardInterrupt as exc:
        detail = str(exc) if isinstance(exc, Interrupted) else ""
        print(f"safelane {name}: interrupted{f'; {detail}' if detail else ''}", file=sys.stderr)
        return 130


def _print(command, result, config, as_json: bool) -> None:
    import json

    if as_json:
        print(json.dumps(command.to_json(result), indent=2))
        return
    text = command.render(result, config)
    if text:
        print(text, end="" if text.endswith("\n") else "\n")


def _refuse(name: str, message: str) -> int:
    from safelane.core.options import one_line

    print(f"safelane {name}: error: {one_line(message)}", file=sys.stderr)
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
