"""``simulate``: roll a scripted policy out on the batched highway and summarise it per density."""

from __future__ import annotations

import platform
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Literal

from safelane.core.checks import MAX_NUM_ENVS, check_range, check_seeds
from safelane.core.options import Command, named_from
from safelane.core.provenance import cpu_model
from safelane.rl.highway.config import HighwayConfig
from safelane.shield.specs import source_names
from safelane.training.runtime.shortcuts import traffic_range

if TYPE_CHECKING:  # pragma: no cover - typing only
    from safelane.rl.agent.evaluation import DensityStats


@dataclass(frozen=True)
class SimulateConfig:
    """Options of ``safelane simulate``."""

    episodes: int = 1000
    """Episodes to run in total (split evenly over the environments)."""
    policy: Literal["random", "rule"] = "rule"
    """Scripted ego policy: ``random`` (uniform actions) or ``rule`` (keep lane, brake on the rule)."""
    num_envs: int = 256
    """Environments stepped together in one batch."""
    seed: int = 0
    """Environment b is seeded seed + b; the random policy is seeded with seed."""
    bin_width: int = 5
    """Width of the traffic-density bins of the summary [vehicles]."""
    highway: HighwayConfig = field(default_factory=HighwayConfig)
    """The simulated highway (its traffic count range is the density range of the summary)."""
    shield: str = named_from(source_names, default="none")
    """Runtime shield the policy drives behind: none, handcrafted, SOURCE@TAU or handcrafted+SOURCE@TAU
    (a predictive shield: SOURCE is {names}; docs/agent.md)."""
    risk_horizon: int = 5
    """k of a predictive shield's risk source."""

    def __post_init__(self) -> None:
        from safelane.shield.specs import parse_shield

        parse_shield(self.shield)
        check_range("risk_horizon", self.risk_horizon, at_least=1)
        check_range("episodes", self.episodes, above=0)
        check_range("num_envs", self.num_envs, at_least=1, at_most=MAX_NUM_ENVS)
        check_range("bin_width", self.bin_width, at_least=1)
        check_seeds("seed", self.seed, self.episodes)


@dataclass(frozen=True)
class SimulateReport:
    """What ``simulate`` prints: per-density rows, the overall row and throughput."""

    config: SimulateConfig
    """The resolved arguments."""
    densities: list[DensityStats]
    """One row per traffic-density bin."""
    overall: DensityStats
    """All episodes together."""
    env_steps: int
    """Environment steps simulated."""
    wall_s: float
    """Wall time [s]."""

    def to_dict(self) -> dict:
        """JSON-friendly form."""
        return {
            "config": asdict(self.config), "densities": [d.to_dict() for d in self.densities],
            "overall": self.overall.to_dict(), "env_steps": self.env_steps, "wall_s": self.wall_s,
            "env_steps_per_s": self.env_steps / max(self.wall_s, 1e-9),
            "machine": cpu_model(), "architecture": platform.machine(),
        }


def run_simulate(cfg: SimulateConfig, progress: bool = True) -> SimulateReport:
    """Run the rollout on ``cfg.highway``."""
    from safelane.core.progress import progress_bar
    from safelane.rl.agent.evaluation import density_bins, overall, run_episodes, summarise
    from safelane.rl.highway.policies import make_policy

    highway = cfg.highway
    policy = make_policy(cfg.policy, highway, seed=cfg.seed)
    with progress_bar(cfg.episodes, f"simulate {cfg.policy}", "ep", disable=not progress,
                      leave=False) as bar:
        collisions = 0

        def on_episode(record) -> None:
            nonlocal collisions
            collisions += record.collided
            bar.update(1)
            bar.set_postfix(collisions=collisions, refresh=False)

        result = run_episodes(policy, cfg.episodes, highway, cfg.num_envs, cfg.seed, on_episode,
                              shield=_shield(cfg, policy))
    bins = density_bins(highway.traffic.count_min, highway.traffic.count_max, cfg.bin_width)
    return SimulateReport(cfg, summarise(result.episodes, bins), overall(result.episodes),
                          result.env_steps, result.wall_s)


def _shield(cfg: SimulateConfig, policy):
    """The runtime shield of ``cfg.shield`` for the rollout's environments (None for none)."""
    from safelane.shield.build import build_shield, parse_shield

    envs = min(cfg.num_envs, cfg.episodes)
    return build_shield(parse_shield(cfg.shield), cfg.highway, envs, cfg.risk_horizon, policy, cfg.seed)


def format_table(report: SimulateReport) -> str:
    """The per-density summary as an aligned text table."""
    head = (f"{'traffic':>8} {'episodes':>8} {'collisions':>10} {'rate':>6} {'95% CI':>15} "
            f"{'responsible':>11} {'95% CI':>15} {'speed m/s':>9} {'lane chg/ep':>11} {'viol/100 st':>11} "
            f"{'return':>8}")
    rows = [head, "-" * len(head)]
    for d in [*report.densities, report.overall]:
        lo, hi = d.collision_ci95
        rlo, rhi = d.responsible_ci95
        rows.append(
            f"{d.label:>8} {d.episodes:>8d} {d.collisions:>10d} {d.collision_rate:>6.3f} "
            f"{f'[{lo:.3f}, {hi:.3f}]':>15} {d.responsible_rate:>11.3f} {f'[{rlo:.3f}, {rhi:.3f}]':>15} "
            f"{d.mean_speed_mps:>9.2f} "
            f"{d.lane_changes_per_episode:>11.2f} {d.rule_violations_per_100_steps:>11.2f} "
            f"{d.mean_return:>8.1f}"
        )
    causes = ", ".join(f"{k} {v}" for k, v in report.overall.collision_causes.items() if v) or "none"
    rows.append(f"collision causes: {causes}; responsible = the ego's fault by RSS (docs/simulator.md)")
    if report.config.shield != "none":
        rows.append(f"shield {report.config.shield}: {report.overall.overrides_per_episode:.2f} actions "
                    "replaced per episode")
    rate = report.env_steps / max(report.wall_s, 1e-9)
    c = report.config
    traffic = c.highway.traffic
    rows.append(f"policy={c.policy} episodes={c.episodes} traffic={traffic.count_min}:{traffic.count_max} "
                f"num_envs={c.num_envs} seed={c.seed}  {report.env_steps} env-steps in "
                f"{report.wall_s:.2f} s ({rate:,.0f}/s)")
    return "\n".join(rows)


COMMAND = Command(
    threads=True, kernels=True,
    config=SimulateConfig,
    run=lambda cfg, session: run_simulate(cfg, progress=session.progress),
    render=lambda report, cfg: format_table(report),
    to_json=SimulateReport.to_dict,
    description="Roll a scripted ego policy out on the batched highway and print, per traffic density, "
                "the collision rate with a 95% Wilson interval, the rate of collisions the ego was "
                "responsible for (RSS) and their causes, mean speed, lane changes and static-rule "
                "violations.",
    shortcuts={"--traffic": traffic_range("highway.traffic")},
)
"""``safelane simulate``."""
