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

from dataclasses import dataclass
from pathlib import Path

from safelane.core.errors import ConfigError
from safelane.core.fileio import write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config, flatten
from safelane.core.rundirs import claim_run_dir
from safelane.training.runtime.agent_runs import NamedPolicy, load_agents
from safelane.training.runtime.backend import (
    BackendConfig,
)
from safelane.training.runtime.records import EvaluationRow
from safelane.training.stages.configs import EvaluateConfig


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

    def __post_init__(self) -> None:
        from safelane.training.stages.configs import check_policy

        check_policy(self.policy)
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

    agents = [(p, run) for run in options.agent for p in load_agents(Path(run))]
    policies = [p for p, _ in agents]
    chosen = named_policy(options.policy)
    if chosen is not None:
        policies.append(chosen[0])
    if not policies:
        raise ConfigError("agent is required (a train-agent run directory), or use policy 'rule'")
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
    rows = evaluate(policies, options.evaluation, progress=session.progress, backend=options.scale_out)
    write_report(rows, out, options.evaluation)
    write_text_atomic(out / OPTIONS_FILE, dump_config(options))
    return EvaluateResult(rows, str(out))


def render(result: EvaluateResult, options: EvaluateOptions) -> str:
    """The per-density table and where the report is."""
    from safelane.training.stages.evaluation import markdown_table

    out = result.out
    return (markdown_table(result.rows, options.evaluation)
            + f"report: {out}/evaluation.md, {out}/evaluation.csv, {out}/collisions.png, "
              f"{out}/pareto.md, {out}/pareto.png")


COMMAND = Command(
    config=EvaluateOptions, run=run_command, render=render,
    to_json=lambda result: [r.to_dict() for r in result.rows],
    description="Evaluate the greedy policies of a train-agent run (every seed in it), or the scripted "
                "rule baseline, over a grid of traffic densities. Writes evaluation.csv, evaluation.md, "
                "collisions.png, the safety-speed Pareto front (pareto.md, pareto.csv, pareto.png) "
                "and config.yaml. The handcrafted shield stays active for handcrafted "
                "agents (it is a runtime shield).",
)
"""``safelane evaluate``."""
