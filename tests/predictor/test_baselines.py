"""The physics baselines against the simulator on hand-built scenes."""

from __future__ import annotations

import numpy as np

from safelane.predictor.baselines import constant_velocity, idm
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.sim import HighwaySim, Scene

# normal drivers only and no random lane changes: the IDM is then all the simulator does
CFG = HighwayConfig.from_dict({"traffic": {"aggressive_share": 0.0, "lane_change_rate_per_s": 0.0}})
RC_DX, RC_DV = 14, 15


def rollout(scene: Scene, action: int, steps: int):
    sim = HighwaySim(1, CFG)
    sim.reset(seeds=[0])
    sim.load_scene(0, scene, seed=0)
    _, now = sim.current()
    actions = [action] + [0] * (steps - 1)
    return now, np.stack([sim.step(np.array([a])).states for a in actions], axis=1)


def test_idm_follows_the_simulator_where_constant_velocity_drifts():
    # a faster car closes in behind the ego and brakes behind it; two cruise in the lane beside
    now, future = rollout(Scene(3.6, 24.0, ((-30.0, 3.6, 30.0), (25.0, 0.0, 24.0), (-10.0, 0.0, 30.0))),
                          action=0, steps=4)
    got = idm(now[:, None], np.zeros((1, 1), np.int64), 4, CFG)
    cv = constant_velocity(now[:, None], 4, CFG.dt_s)
    np.testing.assert_allclose(got[0, :, [RC_DX, RC_DV]], future[0, :, [RC_DX, RC_DV]], atol=1e-4)
    assert np.abs(cv[0, -1, RC_DX] - future[0, -1, RC_DX]) > 5.0
    np.testing.assert_allclose(got[0, 0, 2::3], cv[0, 0, 2::3], atol=1e-4)  # step 1 of dx is CV's


def test_the_ego_takes_its_executed_action_first():
    accelerate = 1
    now, future = rollout(Scene(3.6, 24.0), action=accelerate, steps=3)
    got = idm(now[:, None], np.full((1, 1), accelerate), 3, CFG)
    np.testing.assert_allclose(got[0, :, :2], future[0, :, :2], atol=1e-4)  # ego_y, ego_v
