"""The ``ttc`` risk source: the paper's time-to-collision thresholds as a probability."""

from __future__ import annotations

import numpy as np

from safelane.core.definitions import N_ACTIONS, Action
from safelane.shield.build import build_source
from safelane.shield.query import all_candidates
from safelane.shield.sources.ttc import TimeToCollision

from ..rl.agent.test_oracle import CFG, CLOSING, EMPTY, scene_sim
from .test_sources import scene_query


def test_closing_in_is_certain_risk_and_an_empty_road_none():
    risk = TimeToCollision(CFG, 5).risk(scene_query(scene_sim(CLOSING, EMPTY)), all_candidates(2))
    assert risk.shape == (2, N_ACTIONS) and ((risk >= 0) & (risk <= 1)).all()
    # 22 m behind a car 8 m/s slower: (22 - 8 m) / 8 m/s is under 2 s whatever the ego does in one step
    assert risk[0].min() == 1.0, risk[0]
    assert risk[1].max() == 0.0, risk[1]


def test_braking_lowers_the_risk_between_the_thresholds():
    """At a time to collision between T_hb and T_b, braking harder buys time, so less risk."""
    from safelane.rl.highway.sim import Scene

    sim = scene_sim(Scene(3.6, 30.0, ((40.0, 3.6, 20.0),)))  # (40 - 8) / 10 = 3.2 s to collision
    risk = TimeToCollision(CFG, 5).risk(scene_query(sim), all_candidates(1))[0]
    assert 0.0 < risk[Action.HARD_BRAKE] < risk[Action.BRAKE] < risk[Action.MAINTAIN] < 1.0, risk
    assert risk[Action.MAINTAIN] <= risk[Action.ACCELERATE], risk


def test_it_is_built_by_name_at_the_run_horizon():
    source = build_source("ttc", CFG, 7)
    assert isinstance(source, TimeToCollision) and source.name == "ttc" and source.horizon == 7
    assert np.isfinite(source.risk(scene_query(scene_sim(EMPTY)), all_candidates(1))).all()
