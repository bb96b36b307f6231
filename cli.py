"""The safelane command line: ``python cli.py COMMAND ...`` or the ``safelane`` console script.

This module parses arguments, prints and sets exit codes; the work happens in ``safelane.training``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

EXIT_BAD_INPUT = 2
"""Exit status for bad input (invalid arguments, configs, files)."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def _traffic_range(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO:HI vehicle counts, got {text!r}") from None
    if lo < 0 or hi < lo:
        raise argparse.ArgumentTypeError(f"need 0 <= LO <= HI, got {text!r}")
    return lo, hi


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    from safelane.training.simulate import SimulateConfig

    d = SimulateConfig()
    p = sub.add_parser(
        "simulate", help="roll a scripted policy out and summarise collisions per traffic density",
        description="Roll a scripted ego policy out on the batched highway and print, per traffic "
                    "density, the collision rate with a 95%% Wilson interval, mean speed, lane "
                    "changes and static-rule violations.",
    )
    p.add_argument("--episodes", type=int, default=d.episodes,
                   help=f"episodes in total (default {d.episodes})")
    p.add_argument("--policy", choices=("random", "rule"), default=d.policy,
                   help="random: uniform actions; rule: keep lane, brake when the safety rule says so "
                        f"(default {d.policy})")
    p.add_argument("--traffic", type=_traffic_range, default=(d.traffic_min, d.traffic_max),
                   metavar="LO:HI", help="traffic vehicles per episode, drawn uniformly "
                                         f"(default {d.traffic_min}:{d.traffic_max})")
    p.add_argument("--num-envs", type=int, default=d.num_envs,
                   help=f"environments per batch (default {d.num_envs})")
    p.add_argument("--seed", type=int, default=d.seed, help="environment b is seeded SEED+b (default 0)")
    p.add_argument("--bin-width", type=int, default=d.bin_width,
                   help="density bin width in vehicles (default 5)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(handler=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    from safelane.training.simulate import SimulateConfig, format_table, run_simulate

    cfg = SimulateConfig(episodes=args.episodes, policy=args.policy, traffic_min=args.traffic[0],
                         traffic_max=args.traffic[1], num_envs=args.num_envs, seed=args.seed,
                         bin_width=args.bin_width)
    report = run_simulate(cfg, progress=not (args.no_progress or args.json) and sys.stderr.isatty())
    print(json.dumps(report.to_dict(), indent=2) if args.json else format_table(report))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-command per pipeline stage."""
    parser = _Parser(prog="safelane", description="Safe deep RL for highway driving (Baheri et al.).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    _add_simulate(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    args = build_parser().parse_args(argv)
    from safelane.rl.errors import SafelaneError

    try:
        return args.handler(args)
    except SafelaneError as exc:
        print(f"safelane {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"safelane {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
