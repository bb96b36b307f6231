"""``iterate``: the iterative retraining loop proposed in the paper's discussion.

Each iteration k = 1..N: train the safe agent (``both``) for M more episodes with the current
predictor P_{k-1} → collect C episodes of the current policy into a new dataset version whose parent
is the previous one → fine-tune P_{k-1} on the new episodes plus a replayed fraction of older ones
(``fit-rnn --init-from``) → P_k, whose metadata names its parent artifact and dataset version → swap
P_k into the agent's learned module and continue from the same agent state.

Without ``--from-predictor`` a bootstrap comes first: a handcrafted agent (M episodes) → collect →
fit. A held-out dataset (``NAME-holdout``, recorded once from the starting policy and never trained
on) gives every predictor a fixed yardstick; "drift" is the previous predictor scored on the newest
data before it is fine-tuned on it.

Resumable at iteration granularity: ``OUT/iterate.json`` records each finished sub-step (train,
collect, fit, evaluate) of each iteration with its outputs, a rerun skips them, and an interrupted
training run resumes from its checkpoint, so the final state is the one an uninterrupted loop reaches.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from safelane.core.checks import check_fields, check_range, check_seeds
from safelane.core.errors import ConfigError, rerun_resumes
from safelane.core.fileio import check_directory, write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config, flatten
from safelane.core.rundirs import claim_run_dir
from safelane.datasets.ids import check_name
from safelane.rl.highway.config import HighwayConfig
from safelane.training.runtime.agent_runs import load_agents
from safelane.training.runtime.configs import CollectConfig, EvaluateConfig, FitConfig, TrainAgentConfig
from safelane.training.runtime.records import AgentEvaluation, FitSummary, IterationTrainOutput
from safelane.training.runtime.runner import StageRecord

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.datasets.store import DatasetStore

STATE_FILE = "iterate.json"


@dataclass(frozen=True)
class IterateConfig:
    """The loop: iterations, episodes and the fine-tune settings."""

    iterations: int = 3
    """Iterations N (a rerun with a larger N extends a finished loop)."""
    episodes_per_iteration: int = 500
    """Training episodes M of the safe agent per iteration (and of the bootstrap agent)."""
    collect_episodes: int = 300
    """Episodes C recorded of the current policy per iteration."""
    replay_fraction: float = 0.3
    """Share of each fine-tune's training windows drawn from older iterations' data."""
    from_predictor: str | None = None
    """Starting predictor; none bootstraps one (handcrafted agent -> collect -> fit)."""
    dataset: str = "iterate"
    """Dataset name of the collected versions (the held-out set is NAME-holdout)."""
    fit_max_epochs: int = 3
    """Epochs per fine-tune (the bootstrap fit uses the fit-rnn default)."""
    bootstrap_max_epochs: int = 10
    """Epochs of the bootstrap fit."""
    eval_episodes: int = 500
    """Evaluation episodes of the agent after each iteration (over five densities)."""
    seed: int = 0
    """Seed of the agent and of every collection."""

    def __post_init__(self) -> None:
        check_name(self.dataset)
        check_fields(self, ("iterations", "episodes_per_iteration", "collect_episodes", "fit_max_epochs",
                     "bootstrap_max_epochs", "eval_episodes"), at_least=1)
        densities = len(EvaluateConfig().traffic)  # checked now, not after the first iteration's work
        if self.eval_episodes < densities:
            raise ConfigError(f"eval_episodes must be >= the number of densities ({densities}), "
                              f"got {self.eval_episodes}")
        check_range("replay_fraction", self.replay_fraction, at_least=0.0, below=1.0)
        check_seeds("seed", self.seed)


@dataclass(frozen=True)
class LoopRecord:
    """The layout of ``iterate.json``."""

    config: dict[str, Any]
    """The loop's settings, less ``iterations``."""
    bootstrap: dict[str, Any]
    """Outputs of the bootstrap's finished sub-steps."""
    iterations: list[dict[str, Any]]
    """Outputs of each iteration's finished sub-steps."""


def iterate(cfg: IterateConfig, run_dir: str | Path, store: DatasetStore, progress: bool = True,
            log: Callable[[str], None] = print, options: str | None = None,
            logger: str = "csv") -> dict[str, Any]:
    """Run (or resume) the loop; returns the contents of iterate.json.

    ``options`` (the effective command options, YAML) is written as ``config.yaml`` once the loop
    record has accepted this invocation's settings; ``logger`` (``csv`` or ``tensorboard``) is how its
    trainings and fits log.
    """
    from safelane.predictor.artifact import FrozenPredictor, environment_expectations

    run_dir = check_directory(run_dir, "--run-dir")
    highway = HighwayConfig()
    if cfg.from_predictor is not None:  # before anything is created
        FrozenPredictor.load(cfg.from_predictor, expect=environment_expectations(highway))
    with claim_run_dir(run_dir, "iterate", "--run-dir"):
        return _loop(cfg, run_dir, store, highway, progress, log, options, logger)


def _loop(cfg: IterateConfig, run_dir: Path, store: DatasetStore, highway: HighwayConfig, progress: bool,
          log: Callable[[str], None], options: str | None, logger: str) -> dict[str, Any]:
    """The loop in its claimed run directory (:func:`iterate`)."""
    from safelane.training.stages.collection import collect

    key = f"iterate:{run_dir.resolve()}"
    fixed = {k: v for k, v in asdict(cfg).items() if k != "iterations"}
    state = StageRecord(run_dir / STATE_FILE, LoopRecord, "config", fixed,
                        "only --iterations may change on a rerun", {"bootstrap": {}, "iterations": []})
    if options is not None:
        write_text_atomic(run_dir / OPTIONS_FILE, options)
    predictor = _starting_predictor(cfg, run_dir, store, state, highway, progress, log, logger)
    holdout = state.run(state.data["bootstrap"], "holdout", lambda: collect(
        CollectConfig(dataset=f"{cfg.dataset}-holdout", episodes=cfg.collect_episodes,
                      agent=state.data["bootstrap"].get("agent"),
                      policy="agent" if "agent" in state.data["bootstrap"] else "rule",
                      seed=cfg.seed + 7_000_000, publish_key=f"{key}:holdout"), store,
        command="iterate holdout", progress=progress), log)
    for k in range(1, cfg.iterations + 1):
        if k > len(state.data["iterations"]):
            state.data["iterations"].append({"iteration": k})
        it = state.data["iterations"][k - 1]
        if "evaluate" in it:
            predictor = it["fit"]["artifact"]
            continue
        log(f"[iteration {k}/{cfg.iterations}] predictor {predictor}")
        _iteration(cfg, k, it, predictor, run_dir, store, state, holdout, progress, log, key, logger)
        predictor = it["fit"]["artifact"]
    from safelane.training.reports.iterate import write_iterate_report

    write_iterate_report(run_dir, state.data)
    return state.data


def _starting_predictor(cfg, run_dir, store, state, highway, progress, log, logger) -> str:
    from safelane.training.stages.collection import collect

    if cfg.from_predictor is not None:
        return cfg.from_predictor
    boot = state.data["bootstrap"]
    log("[bootstrap] handcrafted agent -> collect -> fit-rnn")
    agent_dir = run_dir / "bootstrap" / "agent"
    state.run(boot, "agent", lambda: _train(TrainAgentConfig(
        safety="handcrafted", episodes=cfg.episodes_per_iteration, seed=cfg.seed), agent_dir, progress,
        logger=logger), log)
    dataset = state.run(boot, "dataset", lambda: collect(
        CollectConfig(dataset=cfg.dataset, episodes=cfg.collect_episodes, agent=str(agent_dir),
                      seed=cfg.seed + 1_000_000, publish_key=f"iterate:{run_dir.resolve()}:bootstrap"),
        store, command="iterate bootstrap", progress=progress), log)
    fcfg = FitConfig(dataset=dataset, max_epochs=cfg.bootstrap_max_epochs, seed=cfg.seed)
    out = run_dir / "bootstrap" / "predictor"
    fit = state.run_typed(boot, "fit", FitSummary, lambda: _fit(fcfg, store, out, progress, logger), log)
    return fit.artifact


def _iteration(cfg, k, it, predictor, run_dir, store, state, holdout, progress, log, key, logger) -> None:
    from safelane.training.stages.collection import collect
    from safelane.training.stages.evaluation import evaluate

    agent_dir = run_dir / "agent"
    tcfg = TrainAgentConfig(safety="both", episodes=k * cfg.episodes_per_iteration, seed=cfg.seed,
                            predictor=str(predictor))
    state.run_typed(it, "train", IterationTrainOutput, lambda: IterationTrainOutput(
        _train(tcfg, agent_dir, progress, swap=True, logger=logger), str(predictor)), log)
    previous = _previous_dataset(state, k)
    parent_rows = store.manifest(previous).episodes if previous else 0
    dataset = state.run(it, "dataset", lambda: collect(
        CollectConfig(dataset=cfg.dataset, episodes=cfg.collect_episodes, agent=str(agent_dir),
                      parent=previous, seed=cfg.seed + 1_000_000 + 10_000 * k,
                      publish_key=f"{key}:{k}"), store,
        command=f"iterate {k}", progress=progress), log)
    state.run(it, "drift", lambda: _score(predictor, store, dataset, parent_rows), log)
    fcfg = FitConfig(dataset=dataset, init_from=str(predictor), max_epochs=cfg.fit_max_epochs, seed=cfg.seed,
                     new_from_episode=parent_rows, replay_fraction=cfg.replay_fraction,
                     extra_metadata={"iteration": k, "parent_dataset": previous})
    fit_dir = run_dir / f"iter-{k}" / "predictor"
    fit = state.run_typed(it, "fit", FitSummary, lambda: _fit(fcfg, store, fit_dir, progress, logger), log)
    state.run(it, "holdout_metrics", lambda: _score(fit.artifact, store, holdout, 0), log)
    ecfg = EvaluateConfig(episodes=cfg.eval_episodes)
    state.run_typed(it, "evaluate", AgentEvaluation, lambda: AgentEvaluation.of(
        evaluate(load_agents(agent_dir), ecfg, progress=progress)), log)


def _previous_dataset(state: StageRecord, k: int) -> str | None:
    if k > 1:
        return state.data["iterations"][k - 2]["dataset"]
    return state.data["bootstrap"].get("dataset")


def _train(tcfg: TrainAgentConfig, run_dir: Path, progress: bool, swap: bool = False,
           logger: str = "csv") -> str:
    from safelane.training.stages.agent import train_stage

    train_stage(tcfg, run_dir, progress, swap_predictor=swap, logger=logger)
    return str(run_dir)


def _fit(fcfg: FitConfig, store: DatasetStore, out: Path, progress: bool, logger: str = "csv") -> FitSummary:
    from safelane.training.stages.fitting import fit_rnn

    return fit_rnn(fcfg, store, out, progress=progress, replace=True, logger=logger)


def _score(artifact: str, store: DatasetStore, dataset: str, from_episode: int) -> dict[str, Any]:
    """Model-vs-baselines summary of ``artifact`` on the episodes >= ``from_episode`` of a version.

    A dict, not a record: its keys are the horizon report's summary (they grow with the report's
    sections), flat beside ``dataset`` and ``windows`` as ``iterate.json`` has always held them.
    """
    from safelane.predictor.artifact import FrozenPredictor, environment_expectations
    from safelane.predictor.data import load_windows
    from safelane.predictor.scoring import evaluate_windows

    predictor = FrozenPredictor.load(artifact)
    data = load_windows(store, dataset, predictor.metadata["history"], predictor.metadata["horizon"])
    predictor.require(environment_expectations(data.highway))
    index = (data.windows.window_episode >= from_episode).nonzero()[0]
    report = evaluate_windows(predictor, data, index, {"dataset": data.dataset})
    model = report["methods"]["model"]
    return {"dataset": data.dataset, "windows": int(len(index)), **report["summary"],
            "model_fde_m": model["displacement"]["fde"], "model_brier": model["rule"]["within_k"]["brier"]}


@dataclass(frozen=True)
class IterateOptions:
    """Options of ``safelane iterate``."""

    run_dir: Path
    """Loop directory (resumed if it exists)."""
    store: str | None = None
    """Dataset store root (default RUN_DIR/store)."""
    loop: IterateConfig = flatten(default_factory=IterateConfig)
    """The loop."""
    logger: Literal["csv", "tensorboard"] = "csv"
    """How the loop's trainings and fits log: csv, or tensorboard too (each agent and predictor directory
    gains tensorboard/; needs the tensorboard extra)."""


def run_command(options: IterateOptions, session: Session) -> dict[str, Any]:
    """``safelane iterate``: run or resume the loop; returns iterate.json."""
    from safelane.datasets.store import DatasetStore

    run_dir = check_directory(options.run_dir, "run_dir")
    store = DatasetStore(options.store or run_dir / "store")
    try:
        return iterate(options.loop, run_dir, store, progress=session.progress, log=session.log,
                       options=dump_config(options), logger=options.logger)
    except KeyboardInterrupt as exc:
        raise rerun_resumes(exc, str(run_dir)) from None


def render(state: dict[str, Any], options: IterateOptions) -> str:
    """iterations.md, then where the store is and the versions the loop published."""
    report = Path(options.run_dir) / "iterations.md"
    store = options.store or Path(options.run_dir) / "store"
    boot = state.get("bootstrap", {})
    versions = (boot.get("dataset"), boot.get("holdout"), *(it.get("dataset") for it in state["iterations"]))
    published = [v for v in versions if isinstance(v, str)]
    return (report.read_text() if report.exists() else "") + \
        f"\nstore: {store} (published {', '.join(published) or 'nothing yet'}; see it with: safelane " \
        f"datasets list --store {store})"


COMMAND = Command(
    threads=True, kernels=True,
    config=IterateOptions, run=run_command, render=render, to_json=lambda state: state,
    aliases={"--fit-epochs": "fit_max_epochs"},
    description="Each iteration trains the safe agent (both) for M more episodes with the current "
                "predictor, collects C episodes of the current policy into a new dataset version "
                "(parent: the previous one), fine-tunes the predictor from its previous weights on them "
                "plus a replayed fraction of older data, and swaps it in. Without from-predictor a "
                "bootstrap (handcrafted agent -> collect -> fit-rnn) comes first. Writes "
                "RUN_DIR/iterate.json, iterations.csv, iterations.md, iterations.png and config.yaml; a "
                "rerun resumes at the last finished step.",
)
"""``safelane iterate``."""
