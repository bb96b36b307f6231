"""``shield-report``: what each risk source buys behind the shield, from persistence to the oracle.

Every agent of the given train-agent runs drives the same evaluation episodes behind the base shield
and behind the predictive shield of every source at every τ (stacked on the handcrafted shield unless
the base is ``none``). The report pairs each shield with the base by agent (the training variance
cancels), scores each source open loop on the states the base shield visits, and draws the
dose-response curve: collisions avoided against the source's AUPRC (docs/agent.md, "The predictive
shield"; :mod:`safelane.training.reports.shields`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from safelane.core.errors import ConfigError
from safelane.core.fileio import write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config, flatten, named_from
from safelane.core.progress import progress_bar
from safelane.core.rundirs import claim_run_dir
from safelane.shield.specs import source_names
from safelane.training.runtime.agent_runs import NamedPolicy, load_agent_runs
from safelane.training.runtime.configs import BackendConfig, EvaluateConfig


@dataclass(frozen=True)
class ShieldReportOptions:
    """Options of ``safelane shield-report``."""

    agent: tuple[str, ...] = ()
    """train-agent run directories: every seed in each is one agent of the paired comparison."""
    policy: str = "agent"
    """``rule`` or ``module:attribute`` of your own policy: compared beside the agent runs, or alone (one
    policy: the shields are then paired by episode, conditional on it)."""
    source: tuple[str, ...] = named_from(source_names, default=())
    """Risk sources, one point of the curve each: {names} (docs/agent.md lists what each scores)."""
    threshold: tuple[float, ...] = (0.3,)
    """Risk thresholds τ in [0, 1]: every source is evaluated at each; the first is the headline curve's,
    the others trace each source's safety-speed front. Choose them before looking at these episodes."""
    post_hoc: bool = False
    """The thresholds were chosen after seeing results on these agents or episodes (a rerun at a τ that an
    earlier report suggested): the report marks every τ and comparison post-hoc, none confirmatory."""
    base: str = "handcrafted"
    """The shield every other is compared with: handcrafted (the predictive shields stack on it) or
    none (they replace it)."""
    risk_horizon: int = 5
    """k: every source must estimate a violation within this many steps."""
    labeller: str = "none"
    """``oracle:N``: score every source's risk of every candidate against this oracle's on the visited
    states (the counterfactual AUPRC and the shield regret at each τ) and write foresight.md, the share
    of the oracle's gain with its interval and each open-loop metric's rank correlation with collisions
    avoided; none: only the executed action is scored. Costs 8 oracle estimates per labelled step."""
    labelled_every: int = 5
    """With a labeller: label steps 0, M, 2M, ... of each visited episode."""
    out: str | None = None
    """Report directory (default AGENT/shields, or runs/shields-NAME for a policy alone)."""
    evaluation: EvaluateConfig = flatten(default_factory=lambda: EvaluateConfig(episodes=500))
    """The evaluation episodes (the same for every shield)."""
    scale_out: BackendConfig = flatten(default_factory=BackendConfig)
    """Where the shards run."""

    def __post_init__(self) -> None:
        from safelane.shield.specs import check_source, parse_shield

        if self.base not in ("handcrafted", "none"):
            raise ConfigError(f"base must be handcrafted or none, got {self.base!r}")
        if self.risk_horizon < 1:
            raise ConfigError(f"risk_horizon must be >= 1, got {self.risk_horizon}")
        for source in self.source:
            check_source(source.removesuffix("@recorded"))
        for spec in self.shields:
            parse_shield(spec)
        if self.labeller != "none":
            from safelane.training.runtime.configs import counterfactual_samples

            counterfactual_samples(self.labeller)
        if self.labelled_every < 1:
            raise ConfigError(f"labelled_every must be >= 1, got {self.labelled_every}")
        from safelane.training.runtime.configs import check_policy

        check_policy(self.policy)

    @property
    def shields(self) -> list[str]:
        """The base, then every source at every τ (a ``SOURCE@recorded`` source at its recorded τ only)."""
        stack = "handcrafted+" if self.base == "handcrafted" else ""
        plain = [s for s in self.source if not s.endswith("@recorded")]
        recorded = [f"{stack}{s}" for s in self.source if s.endswith("@recorded")]
        return [self.base] + [f"{stack}{s}@{t:g}" for t in self.threshold for s in plain] + recorded

    @property
    def sources(self) -> list[str]:
        """The sources, without ``@recorded``, once each."""
        return list(dict.fromkeys(s.removesuffix("@recorded") for s in self.source))


@dataclass(frozen=True)
class ShieldReportResult:
    """A written shield report."""

    report: dict[str, Any]
    """The content of shields.json."""
    out: str
    """Its directory."""


def run_command(options: ShieldReportOptions, session: Session) -> ShieldReportResult:
    """Evaluate every shield, score every source on the visited states, write the report."""
    import json

    from safelane.training.runtime.user_code import named_policy, write_policies

    if not options.agent and options.policy == "agent":
        raise ConfigError("agent is required (train-agent run directories), or --policy rule or "
                          "module:attribute of your own")
    if not options.source:
        raise ConfigError(f"source is required (risk sources: {source_names()})")
    runs = load_agent_runs(options.agent)
    agents = [p for p, _ in runs]
    chosen = named_policy(options.policy)
    if chosen is not None:
        agents.append(chosen[0])
    from safelane.shield.build import check_shields

    check_shields(options.shields, agents[0].highway, options.risk_horizon, agents[0].policy)
    default = Path(options.agent[0]) / "shields" if options.agent else \
        Path(f"runs/shields-{options.policy.replace(':', '-')}")
    with claim_run_dir(Path(options.out) if options.out else default, "shield-report", "out") as out:
        _report_into(out, agents, options, session)
        write_policies(out, [(p.name, str(run)) for p, run in runs], options.policy,
                       chosen[1] if chosen else None)
        write_text_atomic(out / OPTIONS_FILE, dump_config(options))
        return ShieldReportResult(json.loads((out / "shields.json").read_text()), str(out))


def _report_into(out: Path, agents: list[NamedPolicy], options: ShieldReportOptions, session: Session
                 ) -> None:
    from safelane.training.reports.shields import write_paired_reports
    from safelane.training.stages.evaluation import evaluate, write_report

    named = [replace(a, name=f"{a.name} [{s}]", shield=s, horizon=options.risk_horizon)
             for a in agents for s in options.shields]
    episodes: list = []
    rows = evaluate(named, options.evaluation, progress=session.progress, backend=options.scale_out,
                    episodes=episodes)
    write_report(rows, out, options.evaluation, episodes)
    recorded = recorded_thresholds(agents[0], options)
    open_loop = visited_scores(agents, options, session.progress, recorded)
    lines = write_paired_reports(rows, out, options.base, options.evaluation.episodes, episodes, open_loop,
                                 options.threshold[0], recorded,
                                 "post-hoc" if options.post_hoc else "pre-specified")
    if options.labeller != "none":
        from safelane.training.reports.foresight import write_foresight

        write_foresight(lines, out, options.threshold[0], options.labeller, options.labelled_every)


def recorded_thresholds(agent: NamedPolicy, options: ShieldReportOptions) -> dict[str, float]:
    """The τ each ``SOURCE@recorded`` source's artifact recorded."""
    from safelane.shield.build import build_source, threshold_of
    from safelane.shield.specs import parse_shield

    out = {}
    for s in options.source:
        if s.endswith("@recorded"):
            source = s.removesuffix("@recorded")
            spec = parse_shield(f"{source}@recorded")
            out[source] = threshold_of(spec, build_source(source, agent.highway, options.risk_horizon,
                                                          agent.policy))
    return out


def visited_scores(agents: list[NamedPolicy], options: ShieldReportOptions, progress: bool,
                   recorded: dict[str, float] | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """``{source: {agent: {"auprc", "brier", "windows", "positives"}}}`` on the base shield's episodes.

    With a labeller, also ``cf_auprc`` and ``regret@τ`` at every τ of the report and of ``recorded``
    (the τ each ``SOURCE@recorded`` artifact recorded).
    """
    from safelane.predictor.metrics import average_precision
    from safelane.shield.build import build_source, parse_shield
    from safelane.shield.scoring import score_visited
    from safelane.training.runtime.backend import plan_shards
    from safelane.training.stages.evaluation import runtime_shield

    cfg = options.evaluation
    per_density = cfg.episodes // len(cfg.traffic)
    shards = plan_shards(per_density, cfg.episodes_per_shard, cfg.num_envs, cfg.seed)
    bar = progress_bar(len(agents) * len(cfg.traffic) * len(shards), "score sources", "shard",
                       disable=not progress, leave=False)
    names = options.sources
    out: dict[str, dict[str, dict[str, float]]] = {s: {} for s in names}
    taus = sorted(set(options.threshold) | set((recorded or {}).values()))
    for agent in agents:
        base = replace(agent, shield=parse_shield(options.base).label)
        scores: dict[str, list[np.ndarray]] = {s: [] for s in names}
        labels: list[np.ndarray] = []
        candidates: list = []
        for n in cfg.traffic:
            highway = replace(agent.highway, traffic=replace(agent.highway.traffic, count_min=n, count_max=n))
            for shard in shards:  # the sources as the shield builds them (the oracle seeded by the shard)
                sources = [build_source(s, highway, options.risk_horizon, agent.policy, shard.seed)
                           for s in names]
                labeller = None if options.labeller == "none" else build_source(
                    options.labeller, highway, options.risk_horizon, agent.policy, shard.seed)
                envs = min(cfg.num_envs, shard.episodes)
                visited = score_visited(agent.policy, sources, shard.episodes, highway, cfg.num_envs,
                                        shard.seed, options.risk_horizon,
                                        runtime_shield(base, highway, envs, shard.seed), labeller,
                                        options.labelled_every)
                for s, src in zip(names, sources, strict=True):
                    scores[s].append(visited.scores[src.name])
                labels.append(visited.labels)
                if visited.counterfactual is not None:
                    candidates.append((visited.counterfactual, [src.name for src in sources]))
                bar.update(1)
        y = np.concatenate(labels)
        for s in names:
            p = np.concatenate(scores[s])
            out[s][agent.name] = {"auprc": average_precision(y, p) if y.any() else float("nan"),
                                  "brier": float(np.mean((p - y) ** 2)), "windows": int(len(y)),
                                  "positives": int(y.sum())}
        if candidates:
            _counterfactual_scores(out, agent.name, names, candidates, taus)
    bar.close()
    return out


def _counterfactual_scores(out: dict, agent: str, names: list[str], parts: list, taus: list[float]) -> None:
    """Each source's counterfactual AUPRC and regret at every τ on one agent's labelled steps."""
    from safelane.shield.scoring import counterfactual_auprc, shield_regret

    oracle = np.concatenate([p.oracle for p, _ in parts])
    allowed = np.concatenate([p.allowed for p, _ in parts])
    executed = np.concatenate([p.executed for p, _ in parts])
    for i, s in enumerate(names):
        risks = np.concatenate([p.sources[built[i]] for p, built in parts])
        entry = out[s][agent]
        entry["cf_auprc"] = counterfactual_auprc(risks, oracle, allowed)
        entry["labelled_steps"] = int(len(oracle))
        for tau in taus:
            entry[f"regret@{tau:g}"] = float(np.mean(shield_regret(risks, oracle, allowed, executed, tau)))


def render(result: ShieldReportResult, options: ShieldReportOptions) -> str:
    """shields.md and where the files are."""
    out = Path(result.out)
    return (out / "shields.md").read_text() + \
        f"report: {out}/shields.md, shields.json, curve.png, fronts.png, evaluation.md"


COMMAND = Command(
    threads=True, kernels=True,
    config=ShieldReportOptions, run=run_command, render=render,
    to_json=lambda result: result.report,
    description="What each risk source buys behind the shield: every agent of the runs (or your own "
                "--policy) drives the same evaluation episodes behind the base shield and behind the "
                "predictive shield of each source at each τ; the report pairs them by agent (t-intervals "
                "over agents; with one policy, by episode, conditional on it), scores each "
                "source's AUPRC and Brier on the visited states, and draws collisions avoided against "
                "AUPRC (curve.png) and each source's safety-speed front over τ (fronts.png).",
)
"""``safelane shield-report``."""
