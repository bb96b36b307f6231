"""``evaluate``: trained agents (or the rule baseline) over a grid of traffic densities.

Per density the report gives episodes, collisions, the collision rate with a 95 % Wilson interval, the
rate of collisions the ego was responsible for by RSS (and every collision's class), mean speed and
return with intervals, shield overrides, lane changes and the episodic cost, as ``evaluation.csv``,
``evaluation.md`` and the grouped bar chart ``collisions.png`` (the paper's Fig. 5); the safety-speed
Pareto front of the policies is ``pareto.png`` and ``pareto.md`` (:mod:`safelane.training.reports.pareto`).
The handcrafted shield of ``handcrafted`` agents stays active: it is a runtime shield, so it is part of
the policy being evaluated.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from safelane.core.errors import ConfigError
from safelane.core.fileio import write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config, flatten, named_from
from safelane.core.rundirs import claim_run_dir
from safelane.shield.specs import source_names
from safelane.training.runtime.agent_runs import NamedPolicy, load_agent_runs
from safelane.training.runtime.configs import BackendConfig, EvaluateConfig
from safelane.training.runtime.records import EvaluationRow


@dataclass(frozen=True)
class EvaluateOptions:
    """Options of ``safelane evaluate``."""

    agent: tuple[str, ...] = ()
    """train-agent run directories (every seed in each is evaluated; repeat to compare runs)."""
    policy: str = "agent"
    """``rule`` adds the scripted baseline (alone, or beside the agent runs); ``module:attribute`` adds
    your own policy (an object with ``act(obs, states) -> actions``, or a class or factory that makes
    one from the HighwayConfig), named by it in the report."""
    out: str | None = None
    """Report directory (default AGENT/eval, or runs/eval-rule; runs/eval-NAME for your own policy)."""
    shield: tuple[str, ...] = named_from(source_names, default=())
    """Runtime shields to drive every policy behind instead of its own: none, handcrafted, SOURCE@TAU (a
    predictive shield alone) or handcrafted+SOURCE@TAU (stacked), SOURCE being {names} (docs/agent.md).
    With two or more, every policy drives the same episodes behind each and shields.md compares each
    with the first: paired by agent with two or more agents (and by episode in shields-by-episode.md),
    paired by episode with one policy (conditional on it)."""
    risk_horizon: int = 5
    """k of the predictive shields' risk sources (an artifact must predict this many steps)."""
    post_hoc: bool = False
    """The shields' thresholds were chosen after seeing results on these agents or episodes: shields.md
    and shields.json mark them post-hoc (by default they are pre-specified: stated before the run)."""

    def __post_init__(self) -> None:
        from safelane.shield.specs import parse_shield
        from safelane.training.runtime.configs import check_policy

        check_policy(self.policy)
        for spec in self.shield:
            parse_shield(spec)
        if len(set(self.shield)) != len(self.shield):
            raise ConfigError(f"shield names a shield twice: {', '.join(self.shield)}")
        if self.risk_horizon < 1:
            raise ConfigError(f"risk_horizon must be >= 1, got {self.risk_horizon}")
    evaluation: EvaluateConfig = flatten(default_factory=EvaluateConfig)
    """The density grid and episodes."""
    scale_out: BackendConfig = flatten(default_factory=BackendConfig)
    """Where the shards run (the rows are the same for every choice)."""


@dataclass(frozen=True)
class EvaluateResult:
    """The rows of an evaluation and where its report is."""

    rows: list[EvaluationRow]
    """One row per policy and density."""
    out: str
    """The report directory."""


def run_command(options: EvaluateOptions, session: Session) -> EvaluateResult:
    """``safelane evaluate``: evaluate, write the report and the effective options."""
    from safelane.training.runtime.user_code import named_policy, write_policies

    agents = load_agent_runs(options.agent)
    policies = [p for p, _ in agents]
    chosen = named_policy(options.policy)
    if chosen is not None:
        policies.append(chosen[0])
    if not policies:
        raise ConfigError("agent is required (a train-agent run directory), or use policy 'rule'")
    if options.shield:
        from safelane.shield.build import check_shields

        check_shields(options.shield, policies[0].highway, options.risk_horizon, policies[0].policy)
        policies = [replace(p, name=f"{p.name} [{s}]", shield=s, horizon=options.risk_horizon)
                    for p in policies for s in options.shield]
    own = options.policy.replace(":", "-")  # rule, or a user's module-attribute
    default_out = Path(options.agent[0]) / "eval" if options.agent else Path(f"runs/eval-{own}")
    with claim_run_dir(Path(options.out) if options.out else default_out, "evaluate", "out") as out:
        result = _evaluate_into(out, policies, options, session)
        write_policies(out, [(p.name, str(run)) for p, run in agents], options.policy,
                       chosen[1] if chosen else None)
        return result


def _evaluate_into(out: Path, policies: list[NamedPolicy], options: EvaluateOptions, session: Session
                   ) -> EvaluateResult:
    """Evaluate ``policies`` and write the report into the claimed directory ``out``."""
    from safelane.training.stages.evaluation import evaluate, write_report

    cfg = options.evaluation
    per_density = cfg.episodes // len(cfg.traffic)
    if per_density * len(cfg.traffic) != cfg.episodes:
        session.log(f"note: {cfg.episodes} episodes over {len(cfg.traffic)} densities: {per_density} per "
                    f"density, {per_density * len(cfg.traffic)} in all")
    episodes: list = []
    rows = evaluate(policies, options.evaluation, progress=session.progress, backend=options.scale_out,
                    episodes=episodes)
    write_report(rows, out, options.evaluation, episodes)
    if len(options.shield) >= 2:
        from safelane.training.reports.shields import write_comparison

        write_comparison(rows, out, options.shield[0], options.evaluation.episodes,
                         "post-hoc" if options.post_hoc else "pre-specified", episodes)
    write_text_atomic(out / OPTIONS_FILE, dump_config(options))
    return EvaluateResult(rows, str(out))


def render(result: EvaluateResult, options: EvaluateOptions) -> str:
    """The per-density table and where the report is."""
    from safelane.training.stages.evaluation import markdown_table

    out = result.out
    written = [name for name in ("shields.md", "shields-by-episode.md", "fronts.png")
               if (Path(out) / name).exists()]
    shields = "".join(f", {out}/{name}" for name in written)
    return (markdown_table(result.rows, options.evaluation)
            + f"report: {out}/evaluation.md, {out}/evaluation.csv, {out}/episodes.csv, "
              f"{out}/collisions.png, "
              f"{out}/pareto.md, {out}/pareto.png{shields}")


COMMAND = Command(
    threads=True, kernels=True,
    config=EvaluateOptions, run=run_command, render=render,
    to_json=lambda result: [r.to_dict() for r in result.rows],
    description="Evaluate the greedy policies of a train-agent run (every seed in it), or the scripted "
                "rule baseline, over a grid of traffic densities. Writes evaluation.csv, evaluation.md, "
                "episodes.csv (every episode's row), collisions.png, the safety-speed Pareto front "
                "(pareto.md, pareto.csv, pareto.png) and config.yaml. The handcrafted shield stays active "
                "for handcrafted agents (it is a runtime shield). With two or more --shield, shields.md "
                "compares them: paired by agent, or by episode for one policy.",
)
"""``safelane evaluate``."""
