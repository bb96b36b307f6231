"""Property tests: long random rollouts stay finite, on the road and inside the observation space."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safelane.rl.highway.config import HighwayConfig, TrafficConfig
from safelane.rl.highway.observation import observation_bounds
from safelane.rl.highway.sim import HighwaySim


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**62), lo=st.integers(0, 30), span=st.integers(0, 20),
       n_lanes=st.integers(1, 4), action_seed=st.integers(0, 2**32 - 1))
def test_random_rollouts_stay_finite_and_on_road(seed, lo, span, n_lanes, action_seed):
    capacity = HighwayConfig(n_lanes=n_lanes, traffic=TrafficConfig(0, 0)).traffic_capacity
    lo = min(lo, capacity)
    traffic = TrafficConfig(count_min=lo, count_max=min(lo + span, capacity))
    cfg = HighwayConfig(n_lanes=n_lanes, traffic=traffic)
    sim = HighwaySim(4, cfg)
    obs, states = sim.reset(seeds=[seed + i for i in range(4)])
    low, high = observation_bounds(cfg)
    rng = np.random.default_rng(action_seed)
    for _ in range(400):
        r = sim.step(rng.integers(0, 8, 4))
        for arr in (r.obs, r.states, r.rewards, r.final_obs):
            assert np.all(np.isfinite(arr))
        assert np.all((r.obs >= low) & (r.obs <= high))
        assert np.all((r.states[:, 0] >= 0) & (r.states[:, 0] <= cfg.road_max_y_m))
        kin = sim.kinematics()
        active = np.arange(kin.y_m.shape[1])[None, :] < kin.n_traffic[:, None]
        y = kin.y_m[active]
        assert np.all((y >= 0) & (y <= cfg.road_max_y_m + 1e-9))
        assert np.all(np.isfinite(kin.v_mps[active]))
        assert np.all(np.abs(kin.dx_m[active]) <= cfg.wrap_m)
        assert np.all(r.rewards <= 0.0)
