"""The statistics of a set of evaluation episodes: one type for a density bin and an evaluation row.

:class:`~safelane.rl.agent.evaluation.DensityStats` (a bin of one rollout) and
:class:`~safelane.training.runtime.records.EvaluationRow` (one policy at one density, as the reports
read it) both extend :class:`EpisodeStats`, so each statistic is declared once.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar


@dataclass(frozen=True, kw_only=True)
class EpisodeStats:
    """Aggregate of evaluation episodes."""

    LEADING: ClassVar[tuple[str, ...]] = ()
    """Fields of a subclass that come first in :meth:`to_dict` (its identity: a label, a policy)."""

    episodes: int
    """Episodes aggregated."""
    collisions: int
    """Episodes that ended in a collision."""
    collision_rate: float
    """collisions / episodes."""
    collision_ci95: tuple[float, float]
    """Wilson 95 % interval of the collision rate."""
    responsible_collisions: int
    """Collisions the ego was responsible for by RSS."""
    responsible_rate: float
    """responsible_collisions / episodes."""
    responsible_ci95: tuple[float, float]
    """Wilson 95 % interval of the responsible rate."""
    collision_causes: dict[str, int]
    """Collisions per class (every class of :data:`~safelane.core.definitions.COLLISION_CAUSES` but
    ``none``)."""
    mean_speed_mps: float
    """Step-weighted mean ego speed."""
    mean_speed_ci95: tuple[float, float]
    """95 % interval of the mean speed over episodes (delta method of the step-weighted mean)."""
    lane_changes_per_episode: float
    """Mean ego lane changes per episode."""
    rule_violations_per_100_steps: float
    """Static-rule failures per 100 steps."""
    mean_return: float
    """Mean undiscounted return."""
    mean_return_ci95: tuple[float, float]
    """95 % interval of the mean return over episodes (normal approximation)."""
    cost_per_episode: float
    """Mean episodic cost."""
    overrides_per_episode: float = 0.0
    """Mean actions replaced by the runtime shield per episode."""

    def statistics(self) -> dict[str, Any]:
        """The statistics alone (every field of :class:`EpisodeStats`), by name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(EpisodeStats)}

    def to_dict(self) -> dict[str, Any]:
        """JSON form: the :attr:`LEADING` fields, then the rest in declaration order; intervals as lists."""
        names = [f.name for f in dataclasses.fields(self)]
        order = [*self.LEADING, *(n for n in names if n not in self.LEADING)]
        return {n: _plain(getattr(self, n)) for n in order}


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else dict(value) if isinstance(value, dict) else value
