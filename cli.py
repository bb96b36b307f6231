"""The safelane command line: ``python cli.py COMMAND ...`` or the ``safelane`` console script.

This module parses arguments, prints and sets exit codes; the work happens in ``safelane.training``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import unicodedata
from collections.abc import Sequence
from pathlib import Path

EXIT_BAD_INPUT = 2
"""Exit status for bad input (invalid arguments, configs, files)."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {_one_line(message)} (see --help)\n")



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
    p.add_argument("--seed", type=_seed, default=d.seed, help="environment b is seeded SEED+b (default 0)")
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


def _checked(text: str, parse, kind: str, ok, requirement: str):
    """``parse(text)`` if it parses and passes ``ok``, else an argparse error naming what is needed."""
    try:
        value = parse(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {requirement}, got {text!r}")
    return value


def _finite_float(text: str) -> float:
    return _checked(text, float, "a number", math.isfinite, "a finite number")


def _seed(text: str) -> int:
    return _checked(text, int, "an integer", lambda v: 0 <= v < 2**63, "in 0..2**63-1")


def _positive_int(text: str) -> int:
    return _checked(text, int, "an integer", lambda v: v > 0, "> 0")


def _density_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated vehicle counts, got {text!r}") from None
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"vehicle counts must be >= 0, got {text!r}")
    return values


def _add_train_agent(sub: argparse._SubParsersAction) -> None:
    from safelane.training.train_agent import TrainAgentConfig

    d = TrainAgentConfig()
    p = sub.add_parser(
        "train-agent", help="train DDQN agents: no safety, the handcrafted module, or both modules",
        description="Train DDQN agents (seed Table I) on the batched highway. The run directory gets "
                    "config.json, metrics.csv (per episode), evals.csv (greedy evaluation every "
                    "--eval-every episodes on fixed seeds), learning_curve.png and a resumable "
                    "checkpoint. Several --num-seeds train together in one batched computation.",
    )
    p.add_argument("--safety", choices=("none", "handcrafted", "both"), default=d.safety,
                   help="none: plain DDQN, one replay buffer; handcrafted: the rule shield and "
                        "safe/collision buffers; both: handcrafted plus the learned lookahead module "
                        "(needs --predictor)")
    p.add_argument("--predictor", help="fit-rnn predictor artifact for --safety both (its features, "
                                       "actions and dt must match the environment)")
    p.add_argument("--dynamic-penalty", type=_finite_float, default=d.penalties.dynamic_penalty,
                   help=f"R_dynamic of a predicted violation (default {d.penalties.dynamic_penalty:g})")
    p.add_argument("--episodes", type=_positive_int, default=d.episodes,
                   help=f"training episodes per agent (default {d.episodes})")
    p.add_argument("--seed", type=_seed, default=d.seed, help="seed of the first agent (default 0)")
    p.add_argument("--num-seeds", type=_positive_int, default=d.num_seeds,
                   help="agents with seeds SEED, SEED+1, ... trained together (default 1)")
    p.add_argument("--run-dir", required=True, type=Path, help="run directory (must be new unless --resume)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run (or extend a finished one to more --episodes)")
    p.add_argument("--traffic", type=_traffic_range, default=(5, 25), metavar="LO:HI",
                   help="traffic vehicles per episode (default 5:25)")
    p.add_argument("--eval-every", type=_positive_int, default=d.eval_every,
                   help=f"greedy evaluation period in episodes (default {d.eval_every})")
    p.add_argument("--eval-episodes", type=_positive_int, default=d.eval_episodes,
                   help=f"episodes per greedy evaluation (default {d.eval_episodes})")
    p.add_argument("--checkpoint-every", type=_positive_int, default=d.checkpoint_every_steps,
                   help=f"steps between checkpoints (default {d.checkpoint_every_steps})")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(handler=_run_train_agent)


def _run_train_agent(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from safelane.rl.agent.trainer import SafetyConfig
    from safelane.training.train_agent import TrainAgentConfig, train_agent, with_traffic

    cfg = with_traffic(TrainAgentConfig(
        safety=args.safety, episodes=args.episodes, seed=args.seed, num_seeds=args.num_seeds,
        eval_every=args.eval_every, eval_episodes=args.eval_episodes,
        checkpoint_every_steps=args.checkpoint_every, predictor=args.predictor,
        penalties=SafetyConfig(dynamic_penalty=args.dynamic_penalty)), *args.traffic)
    summary = train_agent(cfg, args.run_dir, resume=args.resume,
                          progress=not (args.no_progress or args.json) and sys.stderr.isatty())
    if args.json:
        print(json.dumps(asdict(summary), indent=2))
    else:
        print(f"trained {len(summary.episodes_done)} agent(s) to {summary.episodes_done} episodes, "
              f"{sum(summary.env_steps)} env-steps at {summary.env_steps_per_s:,.0f}/s this session")
        for row in summary.final_eval:
            print(f"  {row['variant']}/seed{row['seed']}: greedy return {float(row['mean_return']):.1f}, "
                  f"collision rate {float(row['collision_rate']):.2f} at episode {row['episode']}")
        print(f"run directory: {summary.run_dir}")
    return 0


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    from safelane.training.evaluate import EvaluateConfig

    d = EvaluateConfig()
    p = sub.add_parser(
        "evaluate", help="collision rates per traffic density for trained agents or the rule baseline",
        description="Evaluate the greedy policies of a train-agent run (every seed in it), or the "
                    "scripted rule baseline, over a grid of traffic densities. Writes evaluation.csv, "
                    "evaluation.md and collisions.png. The handcrafted shield stays active for "
                    "handcrafted agents (it is a runtime shield).",
    )
    p.add_argument("--agent", type=Path, action="append", default=[],
                   help="train-agent run directory (repeat to compare several runs in one report)")
    p.add_argument("--policy", choices=("agent", "rule"), default="agent",
                   help="rule: add the scripted baseline (alone, or beside the --agent runs)")
    p.add_argument("--episodes", type=_positive_int, default=d.episodes,
                   help=f"episodes per policy, split over the densities (default {d.episodes})")
    p.add_argument("--traffic", type=_density_list, default=d.traffic, metavar="N,N,...",
                   help="traffic vehicle counts (default 5,10,15,20,25)")
    p.add_argument("--seed", type=_seed, default=d.seed, help="first episode seed (default 0)")
    p.add_argument("--num-envs", type=_positive_int, default=d.num_envs,
                   help=f"environments per batch (default {d.num_envs})")
    p.add_argument("--out", type=Path, help="report directory (default AGENT/eval, or runs/eval-rule)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(handler=_run_evaluate)


def _run_evaluate(args: argparse.Namespace) -> int:
    from safelane.core.errors import ConfigError
    from safelane.core.fileio import check_directory
    from safelane.training.evaluate import (
        EvaluateConfig,
        evaluate,
        load_agents,
        markdown_table,
        rule_policy,
        write_report,
    )

    cfg = EvaluateConfig(episodes=args.episodes, traffic=args.traffic, seed=args.seed,
                         num_envs=args.num_envs)
    policies = [p for run in args.agent for p in load_agents(run)]
    if args.policy == "rule":
        policies.append(rule_policy())
    if not policies:
        raise ConfigError("--agent RUN_DIR is required (or use --policy rule)")
    out = check_directory(args.out or (args.agent[0] / "eval" if args.agent else Path("runs/eval-rule")),
                          "--out")
    rows = evaluate(policies, cfg, progress=not (args.no_progress or args.json) and sys.stderr.isatty())
    write_report(rows, out, cfg)
    print(json.dumps(rows, indent=2) if args.json else markdown_table(rows, cfg), end="")
    if not args.json:
        print(f"report: {out}/evaluation.md, {out}/evaluation.csv, {out}/collisions.png")
    return 0


def _add_store_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--store", help="dataset store root (default $SAFELANE_STORE or ./data)")


def _add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect", help="roll a policy out and publish the rollouts as a new dataset version",
        description="Roll a trained agent (greedy; the handcrafted shield active for safe variants, "
                    "as in evaluation) or the rule policy out on the batched simulator and publish a "
                    "new immutable version of a Parquet rollout dataset. Prints its id (NAME@vN).",
    )
    p.add_argument("--agent", help="train-agent run directory of the behaviour policy (first seed)")
    p.add_argument("--policy", choices=("agent", "rule"), default="agent",
                   help="agent: the --agent run's policy; rule: the scripted baseline")
    p.add_argument("--episodes", type=_positive_int, required=True, help="episodes to record")
    p.add_argument("--dataset", required=True, help="dataset name (lowercase letters, digits, _ and -)")
    p.add_argument("--parent", help="version of the same dataset this one extends (e.g. rollouts@v2)")
    p.add_argument("--epsilon", type=_finite_float, default=0.0, help="random-action probability (default 0)")
    p.add_argument("--seed", type=_seed, default=0, help="environment b is seeded SEED+b (default 0)")
    p.add_argument("--num-envs", type=_positive_int, default=256, help="environments per batch")
    _add_store_arg(p)
    p.add_argument("--json", action="store_true", help="print the new version's manifest as JSON")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(handler=_run_collect)


def _run_collect(args: argparse.Namespace) -> int:
    from safelane.datasets.store import DatasetStore
    from safelane.training.collect import CollectConfig, collect, store_root

    cfg = CollectConfig(dataset=args.dataset, episodes=args.episodes, agent=args.agent,
                        policy=args.policy, parent=args.parent, epsilon=args.epsilon, seed=args.seed,
                        num_envs=args.num_envs)
    store = DatasetStore(store_root(args.store))
    version = collect(cfg, store, command=" ".join(sys.argv),
                      progress=not (args.no_progress or args.json) and sys.stderr.isatty())
    print(store.manifest(version).to_json() if args.json else version)
    return 0


def _add_fit_rnn(sub: argparse._SubParsersAction) -> None:
    from safelane.training.fit_rnn import ACCELERATORS, FitConfig

    d = FitConfig(dataset="x")
    p = sub.add_parser(
        "fit-rnn", help="train the LSTM/GRU k-step state predictor on a dataset version and freeze it",
        description="Train the k-step predictor (history h of states and actions -> the next k states) "
                    "on a dataset version with Lightning: episode-aware windows split by episode, "
                    "normalization from the training split, ModelCheckpoint and EarlyStopping on the "
                    "validation loss, CSVLogger. Writes RUN_DIR/config.json, logs/, checkpoints/, the "
                    "accuracy report (report.json, report.md, PNGs: model vs persistence and constant "
                    "velocity on the test split) and the frozen artifact RUN_DIR/predictor.safetensors "
                    "(replaced only when the fit finishes).",
    )
    p.add_argument("--dataset", required=True, help="dataset version, NAME@vN (NAME = its latest)")
    p.add_argument("--cell", choices=("gru", "lstm"), help="recurrent cell (default gru, or the "
                                                           "--init-from artifact's)")
    p.add_argument("--hidden", type=_positive_int, help=f"hidden units (default {d.hidden})")
    p.add_argument("--layers", type=_positive_int, help=f"recurrent layers (default {d.layers})")
    p.add_argument("--history", type=_positive_int, default=d.history,
                   help=f"history steps h (default {d.history})")
    p.add_argument("--horizon", type=_positive_int, default=d.horizon,
                   help=f"predicted steps k (default {d.horizon})")
    p.add_argument("--run-dir", required=True, type=Path, help="run directory (created if needed)")
    p.add_argument("--max-epochs", type=_positive_int, default=d.max_epochs,
                   help=f"epoch limit; early stopping usually ends sooner (default {d.max_epochs})")
    p.add_argument("--patience", type=_positive_int, default=d.patience,
                   help=f"epochs without improvement before stopping (default {d.patience})")
    p.add_argument("--batch-size", type=_positive_int, default=d.batch_size, help=f"default {d.batch_size}")
    p.add_argument("--lr", type=_finite_float, default=d.lr, help=f"Adam learning rate (default {d.lr})")
    p.add_argument("--seed", type=_seed, default=d.seed,
                   help="seed of split, init and batch order (default 0)")

    p.add_argument("--init-from", help="fine-tune from this predictor artifact (keeps its architecture)")
    p.add_argument("--accelerator", choices=ACCELERATORS, default=d.accelerator,
                   help=f"Lightning accelerator (default {d.accelerator})")
    p.add_argument("--fast-dev-run", action="store_true",
                   help="one batch of train and val in a scratch directory: a smoke test that writes nothing")
    p.add_argument("--replace", action="store_true",
                   help="replace the fitted predictor RUN_DIR already holds (refused otherwise)")
    _add_store_arg(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(handler=_run_fit_rnn)


def _run_fit_rnn(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from safelane.datasets.store import DatasetStore
    from safelane.predictor.artifact import FrozenPredictor
    from safelane.training.collect import store_root
    from safelane.training.fit_rnn import FitConfig, fit_rnn

    arch = {}
    if args.init_from:
        parent = FrozenPredictor.load(args.init_from).model.config
        arch = {"cell": parent.cell, "hidden": parent.hidden, "layers": parent.layers}
    arch.update({k: getattr(args, k) for k in ("cell", "hidden", "layers") if getattr(args, k) is not None})
    cfg = FitConfig(dataset=args.dataset, history=args.history, horizon=args.horizon,
                    max_epochs=args.max_epochs, patience=args.patience, batch_size=args.batch_size,
                    lr=args.lr, seed=args.seed, init_from=args.init_from, accelerator=args.accelerator,
                    fast_dev_run=args.fast_dev_run, **arch)
    summary = fit_rnn(cfg, DatasetStore(store_root(args.store)), args.run_dir,
                      progress=not (args.no_progress or args.json) and sys.stderr.isatty(),
                      replace=args.replace)
    if args.json:
        print(json.dumps(asdict(summary), indent=2))
        return 0
    if cfg.fast_dev_run:
        print(f"smoke test passed on {summary.dataset}: one batch of training and validation; "
              "nothing was written")
        return 0
    s = summary.summary

    print(f"fitted {cfg.cell} on {summary.dataset} ({summary.windows['train']:,} training windows) "
          f"in {summary.epochs} epoch(s), {summary.fit_seconds:.0f} s")
    print(f"  test ADE: model {s['model_ade_m']:.3f} m, constant velocity "
          f"{s['constant_velocity_ade_m']:.3f} m, persistence {s['persistence_ade_m']:.3f} m")
    print(f"  violation-within-k AUPRC: model {s['model_auprc_within_k']:.3f}, constant velocity "
          f"{s['constant_velocity_auprc_within_k']:.3f}, persistence {s['persistence_auprc_within_k']:.3f}")
    print(f"  beats constant velocity at every step: {s['beats_constant_velocity_ade_every_step']}")
    print(f"artifact: {summary.artifact}  report: {args.run_dir}/report.md")
    return 0


def _add_predictor_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "predictor-report", help="score a frozen predictor on any dataset version",
        description="Evaluate an existing predictor artifact (and the persistence and constant-velocity "
                    "baselines) on a dataset version, e.g. rollouts of a different policy, and write "
                    "report.json, report.md and the PNGs. On the version it was trained on only its "
                    "test split is used.",
    )
    p.add_argument("--predictor", required=True, help="a predictor .safetensors artifact")
    p.add_argument("--dataset", required=True, help="dataset version, NAME@vN")
    p.add_argument("--out", type=Path, help="report directory (default: beside the artifact)")
    _add_store_arg(p)
    p.add_argument("--json", action="store_true", help="print report.json on stdout")
    p.set_defaults(handler=_run_predictor_report)


def _run_predictor_report(args: argparse.Namespace) -> int:
    from safelane.datasets.store import DatasetStore
    from safelane.training.collect import store_root
    from safelane.training.fit_rnn import predictor_report

    report, out = predictor_report(args.predictor, DatasetStore(store_root(args.store)), args.dataset,
                                   args.out)
    if args.json:
        print((out / "report.json").read_text(), end="")
        return 0
    print((out / "report.md").read_text(), end="")
    chain = " <- ".join(f"{c['artifact']} ({c['dataset']})" for c in report["lineage"])
    print(f"lineage: {chain}\nreport: {out}/report.md, report.json, error_vs_horizon.png, pr_curve.png, "
          "feature_errors.png")
    return 0


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce", help="the paper end to end: baseline, data, predictor, three variants, evaluation",
        description="Train the handcrafted DDQN baseline, collect its rollouts, fit the k-step "
                    "predictor, train the none / handcrafted / both variants for every seed, evaluate "
                    "every policy over the traffic-density grid and write OUT/report.md, "
                    "fig4_learning_curves.png and fig5_collisions.png. Resumable: a rerun skips the "
                    "stages recorded in OUT/stages.json and resumes an interrupted training run.",
    )
    p.add_argument("--scale", choices=("quick", "paper"), default="quick",
                   help="quick: 300 episodes, 1 seed (minutes); paper: 3500 episodes, 3 seeds")
    p.add_argument("--seeds", type=_positive_int, help="agents per variant (overrides the scale)")
    p.add_argument("--episodes", type=_positive_int,
                   help="training episodes per agent (overrides the scale)")
    p.add_argument("--collect-episodes", type=_positive_int,
                   help="episodes recorded for the predictor (overrides the scale)")
    p.add_argument("--eval-episodes", type=_positive_int,
                   help="evaluation episodes per policy, split over 5 densities (overrides the scale)")
    p.add_argument("--out", type=Path, default=Path("runs/repro"),
                   help="output directory (default runs/repro)")
    p.add_argument("--json", action="store_true", help="print stages.json at the end")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(handler=_run_reproduce)


def _run_reproduce(args: argparse.Namespace) -> int:
    from safelane.training.reproduce import ReproduceConfig, reproduce

    cfg = ReproduceConfig(scale=args.scale, seeds=args.seeds, episodes=args.episodes,
                          collect_episodes=args.collect_episodes, eval_episodes=args.eval_episodes)
    progress = not (args.no_progress or args.json) and sys.stderr.isatty()
    stages = reproduce(cfg, args.out, progress=progress,
                       log=lambda line: print(line, file=sys.stderr if args.json else sys.stdout, flush=True))
    if args.json:
        print(json.dumps(stages, indent=2))
    else:
        print((args.out / "report.md").read_text(), end="")
        print(f"report: {args.out}/report.md, fig4_learning_curves.png, fig5_collisions.png")
    return 0


def _add_iterate(sub: argparse._SubParsersAction) -> None:
    from safelane.training.iterate import IterateConfig

    d = IterateConfig()
    p = sub.add_parser(
        "iterate", help="iterative retraining: the predictor keeps learning as the safe agent does",
        description="Each iteration trains the safe agent (both) for M more episodes with the current "
                    "predictor, collects C episodes of the current policy into a new dataset version "
                    "(parent: the previous one), fine-tunes the predictor from its previous weights on "
                    "them plus a replayed fraction of older data, and swaps it in. Without "
                    "--from-predictor a bootstrap (handcrafted agent -> collect -> fit-rnn) comes first. "
                    "Writes RUN_DIR/iterate.json, iterations.csv, iterations.md and iterations.png; a "
                    "rerun resumes at the last finished step.",
    )
    p.add_argument("--iterations", type=_positive_int, default=d.iterations,
                   help=f"N (default {d.iterations}; a larger N extends a finished loop)")
    p.add_argument("--episodes-per-iteration", type=_positive_int, default=d.episodes_per_iteration,
                   help=f"M training episodes per iteration (default {d.episodes_per_iteration})")
    p.add_argument("--collect-episodes", type=_positive_int, default=d.collect_episodes,
                   help=f"C episodes recorded per iteration (default {d.collect_episodes})")
    p.add_argument("--run-dir", type=Path, required=True, help="loop directory (resumed if it exists)")
    p.add_argument("--from-predictor", help="starting predictor artifact (default: bootstrap one)")
    p.add_argument("--replay-fraction", type=_finite_float, default=d.replay_fraction,
                   help=f"share of fine-tune windows from older data (default {d.replay_fraction})")
    p.add_argument("--fit-epochs", type=_positive_int, default=d.fit_max_epochs,
                   help=f"epochs per fine-tune (default {d.fit_max_epochs})")
    p.add_argument("--eval-episodes", type=_positive_int, default=d.eval_episodes,
                   help=f"agent evaluation episodes per iteration (default {d.eval_episodes})")
    p.add_argument("--seed", type=_seed, default=d.seed, help="seed of the agent and collections (default 0)")
    p.add_argument("--store", help="dataset store root (default RUN_DIR/store)")
    p.add_argument("--json", action="store_true", help="print iterate.json at the end")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(handler=_run_iterate)


def _run_iterate(args: argparse.Namespace) -> int:
    from safelane.datasets.store import DatasetStore
    from safelane.training.iterate import IterateConfig, iterate

    cfg = IterateConfig(iterations=args.iterations, episodes_per_iteration=args.episodes_per_iteration,
                        collect_episodes=args.collect_episodes, replay_fraction=args.replay_fraction,
                        from_predictor=args.from_predictor, fit_max_epochs=args.fit_epochs,
                        eval_episodes=args.eval_episodes, seed=args.seed)
    store = DatasetStore(args.store or args.run_dir / "store")
    progress = not (args.no_progress or args.json) and sys.stderr.isatty()
    state = iterate(cfg, args.run_dir, store, progress=progress,
                    log=lambda line: print(line, file=sys.stderr if args.json else sys.stdout, flush=True))
    if args.json:
        print(json.dumps(state, indent=2))
    elif (args.run_dir / "iterations.md").exists():
        print((args.run_dir / "iterations.md").read_text(), end="")
    return 0


def _add_datasets(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("datasets", help="list, show, validate and diff dataset versions",
                       description="Inspect the versioned rollout store.")
    dsub = p.add_subparsers(dest="datasets_command", required=True, metavar="ACTION",
                            parser_class=_Parser)
    lst = dsub.add_parser("list", help="one version id per line, with rows and date")
    _add_store_arg(lst)
    show = dsub.add_parser("show", help="rows, episodes, size, parents, provenance, statistics")
    show.add_argument("id", help="NAME or NAME@vN")
    show.add_argument("--json", action="store_true", help="print the whole manifest as JSON")
    _add_store_arg(show)
    val = dsub.add_parser("validate", help="recompute hashes, check schema, rows and episodes")
    val.add_argument("id", help="NAME or NAME@vN")
    _add_store_arg(val)
    exp = dsub.add_parser("export-mcap", help="write episodes as MCAP for Foxglove (steps + 3D scene)")
    exp.add_argument("id", help="NAME or NAME@vN")
    exp.add_argument("--episodes", type=_density_list, help="episode ids, e.g. 0,3 (default: all)")
    exp.add_argument("--out", type=Path, required=True, help="output .mcap file")
    _add_store_arg(exp)
    imp = dsub.add_parser("import-mcap", help="read an MCAP step channel back into a new version")
    imp.add_argument("path", type=Path, help="an .mcap written by export-mcap")
    imp.add_argument("--dataset", required=True, help="dataset name of the new version")
    _add_store_arg(imp)
    dif = dsub.add_parser("diff", help="compare two versions")
    dif.add_argument("a")
    dif.add_argument("b")
    dif.add_argument("--json", action="store_true")
    _add_store_arg(dif)
    p.set_defaults(handler=_run_datasets)


def _run_datasets(args: argparse.Namespace) -> int:
    from safelane.datasets.store import DatasetStore, StoreError
    from safelane.datasets.validate import diff, validate
    from safelane.training.collect import store_root

    store = DatasetStore(store_root(args.store))
    action = args.datasets_command
    if action == "list":
        unreadable = 0
        for name in store.names():
            for v in store.versions(name):
                try:
                    m = store.manifest(f"{name}@v{v}")
                except StoreError as exc:
                    unreadable += 1
                    print(f"safelane datasets list: {_one_line(str(exc))}", file=sys.stderr)
                    continue
                print(f"{m.id}\t{m.rows} rows\t{m.episodes} episodes\t{m.created_at}")
        return 1 if unreadable else 0
    if action == "show":
        m = store.manifest(args.id)
        if args.json:
            print(m.to_json())
            return 0
        print(f"{m.id}: {m.rows} rows, {m.episodes} episodes, {m.bytes:,} bytes in {len(m.files)} file(s)")
        print(f"  created  {m.created_at}; schema {m.schema_version}")
        print(f"  parents  {', '.join(m.parents) or '-'}  (lineage: {' <- '.join(store.lineage(m.id))})")
        prov = m.provenance
        print(f"  policy   {prov.get('policy')}  checkpoint sha256 {prov.get('policy_checkpoint_sha256')}")
        print(f"  command  {prov.get('command')}")
        print(f"  code     {prov.get('code_version')}; seed {prov.get('seed')}")
        st = m.statistics
        reward = st.get("reward")
        mean = f"{reward['mean']:.3f}" if isinstance(reward, dict) and isinstance(reward.get("mean"),
                                                                                    int | float) else "?"
        print(f"  collisions {st.get('collisions')}, overrides {st.get('overrides')}, "
              f"truncations {st.get('truncations')}; reward mean {mean}")
        return 0
    if action == "validate":
        problems = validate(store, args.id)
        ident = store.resolve(args.id)
        if problems:
            print(f"{ident}: {len(problems)} problem(s)")
            for line in problems:
                print(f"  {line}")
            return 1
        print(f"{ident}: ok ({store.manifest(ident).rows} rows verified)")
        return 0
    if action == "export-mcap":
        from safelane.core.fileio import check_file_target
        from safelane.datasets.mcap import export_mcap
        from safelane.rl.highway.config import HighwayConfig

        check_file_target(args.out, "--out")
        ident = store.resolve(args.id)
        frame = store.read_pandas(ident)
        if args.episodes is not None:
            missing = sorted(set(args.episodes) - set(frame["episode_id"].tolist()))
            if missing:
                raise StoreError(f"{ident} has no episode {missing[0]}")
            frame = frame[frame["episode_id"].isin(args.episodes)].reset_index(drop=True)
        highway = HighwayConfig.from_dict(store.manifest(ident).provenance.get("highway", {}),
                                          f"{ident} provenance highway")
        n = export_mcap(frame, args.out, str(ident), lane_width_m=highway.lane_width_m,
                        n_lanes=highway.n_lanes)
        print(f"wrote {n} steps of {ident} to {args.out}")
        return 0
    if action == "import-mcap":
        from safelane.datasets.publishing import import_mcap_version

        print(import_mcap_version(store, args.dataset, args.path, command=" ".join(sys.argv)))
        return 0
    out = diff(store, args.a, args.b)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{out['a']} -> {out['b']}: rows {out['rows'][0]} -> {out['rows'][1]}, episodes "
          f"{out['episodes'][0]} -> {out['episodes'][1]}, files shared {out['files_shared']}, only in "
          f"{out['a']} {out['files_only_in_a']}, only in {out['b']} {out['files_only_in_b']}")
    print(f"  policy {out['policy'][0]} -> {out['policy'][1]}; collisions {out['collisions'][0]} -> "
          f"{out['collisions'][1]}; overrides {out['overrides'][0]} -> {out['overrides'][1]}")
    changed = sorted(out["feature_mean_change"].items(), key=lambda kv: -abs(kv[1]))[:5]
    print("  largest feature mean changes: " + ", ".join(f"{k} {v:+.3f}" for k, v in changed))
    return 0



def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-command per pipeline stage."""
    parser = _Parser(prog="safelane", description="Safe deep RL for highway driving (Baheri et al.).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    _add_simulate(sub)
    _add_train_agent(sub)
    _add_evaluate(sub)
    _add_collect(sub)
    _add_fit_rnn(sub)
    _add_predictor_report(sub)
    _add_reproduce(sub)
    _add_iterate(sub)
    _add_datasets(sub)
    return parser


def _one_line(text: str) -> str:
    """``text`` with line breaks and other control characters escaped, so it prints as one line."""
    return "".join(repr(c)[1:-1] if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp") else c
                   for c in text)


def _refuse(command: str, message: str) -> int:
    print(f"safelane {command}: error: {_one_line(message)}", file=sys.stderr)
    return EXIT_BAD_INPUT


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    args = build_parser().parse_args(argv)
    from safelane.core.errors import SafelaneError

    try:
        return args.handler(args)
    except SafelaneError as exc:
        return _refuse(args.command, str(exc))
    except OSError as exc:  # the file system refused (a path that cannot be read or written)
        return _refuse(args.command, f"{exc.strerror or exc}{f': {exc.filename}' if exc.filename else ''}")
    except MemoryError:
        return _refuse(args.command, "out of memory (ask for a smaller run)")

    except KeyboardInterrupt:
        print(f"safelane {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
