"""``reproduce``: the seed paper's experiment end to end, resumable stage by stage.

Stages, in order (each records its outputs in ``OUT/stages.json`` when it finishes; a rerun skips
the finished ones and resumes an interrupted training run from its checkpoint):

1. ``handcrafted``: train the handcrafted DDQN for every seed. It is both the data-collection
   baseline of the paper and the ``handcrafted`` variant of the comparison (training it twice would
   give the same agents, the runs are seeded).
2. ``collect``: roll the first seed's greedy, shielded policy out into a new dataset version.
3. ``fit``: fit the k-step predictor on it (``fit-rnn``) and freeze it.
4. ``none`` and ``both``: train the other two variants for every seed (``both`` with the predictor),
   then ``lagrangian`` (the constrained-RL baseline) when ``--variants`` includes it.
5. ``evaluate``: every trained policy and the scripted rule over the traffic-density grid (with the
   safety-speed Pareto front, ``eval/pareto.*``).
6. ``report``: ``report.md``, ``claims.json``, ``fig4_learning_curves.png`` and ``fig5_collisions.png``
   (the pre-stated endpoints of docs/reproduce.md; no wall-clock times, which stay in stages.json) and
   the Pareto front of every policy against the rule.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, Literal

from safelane.core.errors import ConfigError, rerun_resumes
from safelane.core.fileio import check_directory, write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config, flatten
from safelane.core.rundirs import claim_run_dir
from safelane.rl.agent.config import VARIANTS
from safelane.training.runtime.agent_runs import load_agents, rule_policy, started
from safelane.training.runtime.backend import map_shards
from safelane.training.runtime.configs import (
    ARTIFACT_NAME,
    INLINE,
    BackendConfig,
    CollectConfig,
    EvaluateConfig,
    FitConfig,
    TrainAgentConfig,
)
from safelane.training.runtime.records import (
    CollectOutput,
    EvaluationOutput,
    FitSummary,
    ReportOutput,
    TrainOutput,
    rows_json,
)
from safelane.training.runtime.runner import StageRecord

STAGES_FILE = "stages.json"
DATASET_NAME = "rollouts"
PAPER_VARIANTS = ("none", "handcrafted", "both")
"""The variants of the paper's comparison (always trained)."""


@dataclass(frozen=True)
class Scale:
    """How big a reproduction is."""

    episodes: int
    """Training episodes per agent."""
    seeds: int
    """Agents per variant (seeds 0..seeds-1)."""
    collect_episodes: int
    """Episodes of the baseline policy recorded for the predictor."""
    fit_max_epochs: int
    """Epoch limit of the predictor fit."""
    eval_episodes: int
    """Evaluation episodes per trained policy, split over the densities."""
    eval_every: int = 100
    """Greedy evaluation period during training (episodes)."""
    block: int = 100
    """Episodes per point of the Fig. 4 learning curve."""
    variants: tuple[str, ...] = PAPER_VARIANTS
    """Variants trained and evaluated: the paper's three, and ``lagrangian`` if asked."""


SCALES = {
    "quick": Scale(episodes=300, seeds=1, collect_episodes=300, fit_max_epochs=4, eval_episodes=1000,
                   eval_every=50, block=50),
    "paper": Scale(episodes=3500, seeds=8, collect_episodes=2700, fit_max_epochs=12, eval_episodes=3000),
}
"""``paper``: the paper's Table I (3,500 episodes) for 8 seeds (the most that fit in an hour on 2 cores,
trained as one batch per variant), ~500k transitions for the predictor and 3,000 evaluation episodes per
policy; ``quick``: the same pipeline small enough for ``make run``."""


@dataclass(frozen=True)
class ReproduceConfig:
    """How big the reproduction is (a scale and its overrides)."""

    scale: Literal["quick", "paper"] = "quick"
    """quick: 300 episodes, 1 seed (minutes); paper: 3,500 episodes, 8 seeds (the paper's Table I)."""
    seeds: int | None = None
    """Overrides the scale's number of seeds."""
    episodes: int | None = None
    """Overrides the scale's training episodes per agent."""
    collect_episodes: int | None = None
    """Overrides the scale's recorded episodes."""
    eval_episodes: int | None = None
    """Overrides the scale's evaluation episodes per policy."""
    variants: tuple[str, ...] = ()
    """Variants to train besides the paper's none, handcrafted and both (which the claims need):
    ``lagrangian`` adds the constrained-RL baseline with the same seeds and evaluation."""

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ConfigError(f"unknown scale {self.scale!r} (choose {', '.join(SCALES)})")
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ConfigError(f"unknown variant {unknown[0]!r} (choose {', '.join(VARIANTS)})")
        for name in _OVERRIDES:
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")

    def resolved(self) -> Scale:
        """The scale with the overrides applied."""
        given = {name: getattr(self, name) for name in _OVERRIDES if getattr(self, name) is not None}
        extra = tuple(v for v in VARIANTS if v in self.variants and v not in PAPER_VARIANTS)
        return replace(SCALES[self.scale], **given, variants=PAPER_VARIANTS + extra)


_OVERRIDES = ("seeds", "episodes", "collect_episodes", "eval_episodes")


@dataclass(frozen=True)
class StagesRecord:
    """The layout of ``stages.json``."""

    scale: dict[str, Any]
    """The resolved :class:`Scale` the reproduction was started with."""
    done: dict[str, dict[str, Any]]
    """Outputs of each finished stage, by stage name."""


def reproduce(cfg: ReproduceConfig, out: str | Path, progress: bool = True,
              log: Callable[[str], None] = print, options: str | None = None,
              backend: BackendConfig = INLINE) -> dict[str, Any]:
    """Run (or resume) every stage; returns the contents of stages.json.

    ``options`` (the effective command options, YAML) is written as ``config.yaml`` once the stage
    record has accepted this invocation's settings. With the Ray backend every (variant, seed) is a
    training task of its own in ``agents/VARIANT/seedK`` (``handcrafted`` and ``none`` together,
    then ``both`` after the predictor), and collection and evaluation run their shards on Ray
    workers; every output equals the inline run's, whose seeds train in lockstep in
    ``agents/VARIANT``. ``OUT`` must then be on a filesystem the workers share.
    """
    out = check_directory(out, "--out")
    with claim_run_dir(out, "reproduce", "--out"):
        return _stages(cfg, out, progress, log, options, backend)


def _stages(cfg: ReproduceConfig, out: Path, progress: bool, log: Callable[[str], None], options: str | None,
            backend: BackendConfig) -> dict[str, Any]:
    """Every stage in the claimed output directory (:func:`reproduce`), in the order of the docstring."""
    scale = cfg.resolved()
    stages = StageRecord(out / STAGES_FILE, StagesRecord, "scale", asdict(scale),
                         "use a new --out, or the scale it was started with", {"done": {}})
    if options is not None:
        write_text_atomic(out / OPTIONS_FILE, options)
    run = _Reproduction(scale, out, progress, backend, stages.data["done"])
    done = stages.data["done"]

    def stage(name: str, kind: type, work: Callable[[], Any]) -> Any:
        return stages.run_typed(done, name, kind, work, log)

    stage("handcrafted", TrainOutput, lambda: run.train("handcrafted"))
    dataset = stage("collect", CollectOutput, run.collect).dataset
    predictor = stage("fit", FitSummary, lambda: run.fit(dataset))
    stage("none", TrainOutput, lambda: run.train("none"))
    stage("both", TrainOutput, lambda: run.train("both", str(out / "predictor" / ARTIFACT_NAME)))
    for extra in scale.variants[len(PAPER_VARIANTS):]:
        stage(extra, TrainOutput, lambda extra=extra: run.train(extra))
    stage("evaluate", EvaluationOutput, run.evaluate)
    stage("report", ReportOutput, lambda: run.report(dataset, predictor))
    return stages.data


class _Reproduction:
    """The stages of one reproduction, each a method returning its typed outputs.

    On Ray, ``none`` trains beside ``handcrafted`` (it needs no predictor either); its outputs wait in
    :attr:`trained_beside` until its own stage asks for them.
    """

    def __init__(self, scale: Scale, out: Path, progress: bool, backend: BackendConfig,
                 done: dict[str, Any]) -> None:
        from safelane.datasets.store import DatasetStore

        self.scale, self.out, self.progress, self.backend, self.done = scale, out, progress, backend, done
        self.store = DatasetStore(out / "store")
        self.runs = out / "agents"
        self.on_ray = backend.backend == "ray"
        self.trained_beside: dict[str, TrainOutput] = {}

    def _tasks(self, variant: str, predictor: str | None = None) -> list[TrainTask]:
        """One task for all seeds, or one per seed on Ray (a started run keeps its layout)."""
        from safelane.training.reports.reproduce import variant_runs

        runs = self.runs
        apart = variant_runs(runs, variant) != [runs / variant] or \
            (self.on_ray and not started(runs / variant))
        seeds = range(self.scale.seeds) if apart else [None]
        return [TrainTask(variant, predictor, seed) for seed in seeds]

    def train(self, variant: str, predictor: str | None = None) -> TrainOutput:
        """Train (or resume) every seed of ``variant``."""
        if variant in self.trained_beside:
            return self.trained_beside.pop(variant)
        tasks = self._tasks(variant, predictor)
        if self.on_ray and variant == "handcrafted" and "none" not in self.done:
            tasks += self._tasks("none")
        trainer = partial(_VariantTrainer, self.scale, self.runs, self.progress and not self.on_ray)
        results = map_shards(self.backend, trainer, train_variant, tasks)
        steps: dict[str, list[tuple[int, float]]] = {}
        for task, result in zip(tasks, results, strict=True):
            steps.setdefault(task.variant, []).append(result)
        outputs = {v: _train_output(self.runs / v, r) for v, r in steps.items()}
        self.trained_beside.update({v: o for v, o in outputs.items() if v != variant})
        return outputs[variant]

    def collect(self) -> CollectOutput:
        """Roll the first handcrafted seed's greedy, shielded policy out into ``rollouts``."""
        from safelane.training.reports.reproduce import variant_runs
        from safelane.training.stages.collection import collect

        cfg = CollectConfig(dataset=DATASET_NAME, episodes=self.scale.collect_episodes,
                            agent=str(variant_runs(self.runs, "handcrafted")[0]), seed=10_000_000,
                            publish_key="reproduce:collect")
        return CollectOutput(collect(cfg, self.store, command="reproduce", progress=self.progress,
                                     backend=self.backend))

    def fit(self, dataset: str) -> FitSummary:
        """Fit and freeze the k-step predictor on ``dataset``."""
        from safelane.training.stages.fitting import fit_rnn

        return fit_rnn(FitConfig(dataset=dataset, max_epochs=self.scale.fit_max_epochs), self.store,
                       self.out / "predictor", progress=self.progress, replace=True)

    def evaluate(self) -> EvaluationOutput:
        """Every trained policy and the rule over the density grid, into ``eval/``."""
        from safelane.training.reports.reproduce import variant_runs
        from safelane.training.stages.evaluation import evaluate, write_report

        ecfg = EvaluateConfig(episodes=self.scale.eval_episodes)
        policies = [p for v in self.scale.variants for run in variant_runs(self.runs, v)
                    for p in load_agents(run)]
        policies.append(rule_policy())
        rows = evaluate(policies, ecfg, progress=self.progress, backend=self.backend)
        write_report(rows, self.out / "eval", ecfg)
        write_text_atomic(self.out / "eval" / "rows.json", rows_json(rows))
        return EvaluationOutput(str(self.out / "eval"), len(policies))

    def report(self, dataset: str, predictor: FitSummary) -> ReportOutput:
        """report.md, claims.json and the figures."""
        from safelane.training.reports.reproduce import write_reproduce_report

        return ReportOutput(**write_reproduce_report(self.out, self.scale, dataset, asdict(predictor)))


def _train_output(run_dir: Path, results: list[tuple[int, float]]) -> TrainOutput:
    """A variant's outputs from its tasks' (env_steps, env_steps_per_s), summed over seeds trained apart."""
    rate = 0.0
    for _, per_s in results:
        rate = round(rate + per_s, 1)
    return TrainOutput(str(run_dir), sum(steps for steps, _ in results), rate)


@dataclass(frozen=True)
class TrainTask:
    """One variant's training run: all of its seeds, or one."""

    variant: str
    """``none``, ``handcrafted``, ``both`` or ``lagrangian``."""
    predictor: str | None = None
    """The frozen predictor of ``both``."""
    seed: int | None = None
    """None: every seed in one run ``runs/VARIANT``; else that seed alone in ``runs/VARIANT/seedK``
    (seed k trained alone learns exactly what it learns beside the others: a test checks it)."""


class _VariantTrainer:
    """What a worker trains variants with: the scale and where the runs go."""

    def __init__(self, scale: Scale, runs: Path, progress: bool = False) -> None:
        self.scale, self.runs, self.progress = scale, runs, progress


def train_variant(trainer: _VariantTrainer, task: TrainTask) -> tuple[int, float]:
    """Train (or resume) ``runs/VARIANT`` to the scale's episodes; its env steps and their rate."""
    from safelane.training.stages.agent import train_stage

    scale, run_dir = trainer.scale, trainer.runs / task.variant
    tcfg = TrainAgentConfig(safety=task.variant, episodes=scale.episodes, num_seeds=scale.seeds,
                            eval_every=scale.eval_every, predictor=task.predictor)
    if task.seed is not None:
        tcfg, run_dir = replace(tcfg, seed=task.seed, num_seeds=1), run_dir / f"seed{task.seed}"
    summary = train_stage(tcfg, run_dir, trainer.progress)
    return sum(summary.env_steps), round(summary.env_steps_per_s, 1)


@dataclass(frozen=True)
class ReproduceOptions:
    """Options of ``safelane reproduce``."""

    out: str = "runs/repro"
    """Output directory (resumed if it exists)."""
    reproduction: ReproduceConfig = flatten(default_factory=ReproduceConfig)
    """The scale."""
    scale_out: BackendConfig = flatten(default_factory=BackendConfig)
    """Where training runs, collection and evaluation run (the outputs are the same for every choice)."""


def run_command(options: ReproduceOptions, session: Session) -> dict[str, Any]:
    """``safelane reproduce``: run or resume every stage; returns stages.json."""
    try:
        return reproduce(options.reproduction, options.out, progress=session.progress, log=session.log,
                         options=dump_config(options), backend=options.scale_out)
    except KeyboardInterrupt as exc:
        raise rerun_resumes(exc, options.out) from None


def render(stages: dict[str, Any], options: ReproduceOptions) -> str:
    """report.md and where the figures are."""
    out = Path(options.out)
    times = ", ".join(f"{name} {record['wall_s']:.0f} s" for name, record in stages["done"].items())
    store = out / "store"
    published = stages["done"].get("collect", {}).get("dataset", "-")
    return (out / "report.md").read_text() + f"\nstage wall times: {times}\n" \
        f"report: {out}/report.md, claims.json, fig4_learning_curves.png, fig5_collisions.png (and " \
        "PDFs)\n" \
        f"store: {store} (published {published}; see it with: safelane datasets list --store {store})"


COMMAND = Command(
    threads=True, kernels=True,
    config=ReproduceOptions, run=run_command, render=render, to_json=lambda stages: stages,
    description="Train the handcrafted DDQN baseline, collect its rollouts, fit the k-step predictor, "
                "train the none / handcrafted / both variants for every seed, evaluate every policy over "
                "the traffic-density grid and write OUT/report.md, fig4_learning_curves.png and "
                "fig5_collisions.png. Resumable: a rerun skips the stages recorded in OUT/stages.json "
                "and resumes an interrupted training run.",
)
"""``safelane reproduce``."""
