"""The learned safety module: penalties and collision samples, padding, and 'never' = handcrafted."""

import numpy as np
import pytest

from safelane.rl.agent.config import AgentSpec, DDQNConfig, SafetyConfig
from safelane.rl.agent.trainer import DDQNTrainer
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states
from safelane.shield.learned import LearnedSafety

DDQN = DDQNConfig(learning_starts=50, batch_size=16, buffer_size=2000, collision_buffer_size=500)


class StubPredictor:
    """Predicts the last state for k steps, with the ego-lane front vehicle at ``front_dx``."""

    def __init__(self, front_dx: float, history: int = 3, horizon: int = 2) -> None:
        self.metadata = {"history": history, "horizon": horizon}
        self.front_dx = front_dx
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def predict(self, states, actions):
        self.calls.append((states.copy(), actions.copy()))
        out = np.repeat(states[:, -1:], self.metadata["horizon"], axis=1).copy()
        out[:, :, 5], out[:, :, 6] = self.front_dx, 0.0   # FC dx, dv
        return out


def trainer(variant, predictor=None, n=2):
    specs = [AgentSpec(s, variant) for s in range(n)]
    extra = None if predictor is None else {"both": [LearnedSafety(predictor, HighwayConfig(), 7.0, n)]}
    return DDQNTrainer(specs, HighwayConfig(), DDQN, SafetyConfig(), episodes=3, eval_every=10**6,
                       eval_episodes=1, extra_modules=extra)


def test_a_predicted_violation_gives_the_penalty_and_a_collision_sample():
    tr = trainer("both", StubPredictor(front_dx=1.0))
    before = tr.collision.arrays()["size"].copy()
    obs_before = tr.obs.copy()
    tr.step()
    module = tr.modules[1][0]
    assert tr.module_counts["violations_dynamic"].tolist() == [1, 1]
    stored = tr.collision.arrays()
    assert (stored["size"] - before >= 1).all()
    slot = stored["size"] - 1
    rewards = stored["rewards"][np.arange(2), slot]
    assert (rewards <= -7.0).all()
    np.testing.assert_array_equal(stored["obs"][np.arange(2), slot], obs_before)
    expected_next = normalize_states(module.last_prediction[:, 0], HighwayConfig())
    np.testing.assert_allclose(stored["next_obs"][np.arange(2), slot], expected_next, rtol=1e-6)


def test_a_predictor_that_never_predicts_a_violation_trains_exactly_like_handcrafted():
    hc, both = trainer("handcrafted"), trainer("both", StubPredictor(front_dx=120.0))
    for _ in range(300):
        hc.step()
        both.step()
    a, b = hc.arrays(), both.arrays()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert both.module_counts["violations_dynamic"].sum() == 0


def test_history_is_padded_with_the_first_pair_at_episode_start():
    stub = StubPredictor(front_dx=120.0, history=3)
    module = LearnedSafety(stub, HighwayConfig(), 10.0, num_envs=2)
    s = lambda v: np.full((2, 20), v, dtype=np.float32)  # noqa: E731
    module.post_action(s(1.0), np.array([4, 5]), s(2.0), np.zeros(2, bool))
    states, actions = stub.calls[-1]
    assert (states == 1.0).all() and actions.tolist() == [[4, 4, 4], [5, 5, 5]]
    module.post_action(s(2.0), np.array([1, 1]), s(3.0), np.zeros(2, bool))
    module.episode_start(np.array([False, True]))
    module.post_action(s(3.0), np.array([2, 2]), s(4.0), np.zeros(2, bool))
    states, actions = stub.calls[-1]
    assert states[0, :, 0].tolist() == [1.0, 2.0, 3.0] and actions[0].tolist() == [4, 1, 2]
    assert states[1, :, 0].tolist() == [3.0, 3.0, 3.0] and actions[1].tolist() == [2, 2, 2]


def test_module_history_survives_a_checkpoint_round_trip():
    tr = trainer("both", StubPredictor(front_dx=120.0))
    for _ in range(5):
        tr.step()
    arrays = tr.arrays()
    assert "module_state.dynamic.states" in arrays
    fresh = trainer("both", StubPredictor(front_dx=120.0))
    fresh.load(arrays)
    np.testing.assert_array_equal(fresh.modules[1][0].states, tr.modules[1][0].states)


def test_negative_penalty_is_refused():
    with pytest.raises(ValueError, match="penalty"):
        LearnedSafety(StubPredictor(1.0), HighwayConfig(), -1.0, 1)


class StubRiskPredictor(StubPredictor):
    """A safe point prediction and a fixed ``P(violation within k)`` per environment."""

    def __init__(self, p_within: list[float]) -> None:
        super().__init__(front_dx=120.0)
        self.p_within = np.asarray(p_within, dtype=np.float32)

    def predict_with_risk(self, states, actions):
        risk = np.repeat(self.p_within[:, None], self.metadata["horizon"] + 1, axis=1)
        return self.predict(states, actions), risk


def risk_trainer(p_within, threshold, proportional):
    module = LearnedSafety(StubRiskPredictor(p_within), HighwayConfig(), 8.0, 2, threshold, proportional)
    return DDQNTrainer([AgentSpec(0, "both"), AgentSpec(1, "both")], HighwayConfig(), DDQN, SafetyConfig(),
                       episodes=3, eval_every=10**6, eval_episodes=1, extra_modules={"both": [module]})


@pytest.mark.parametrize("proportional", [False, True])
def test_the_risk_signal_flags_at_the_threshold_and_scales_the_penalty(proportional):
    tr = risk_trainer([0.25, 0.75], threshold=0.5, proportional=proportional)
    before = tr.collision.arrays()["size"].copy()
    tr.step()
    assert tr.module_counts["violations_dynamic"].tolist() == [0, 1]   # the point margin is safe for both
    stored = tr.collision.arrays()
    assert stored["size"][1] - before[1] >= 1
    reward = stored["rewards"][1, stored["size"][1] - 1]
    assert reward <= (-8.0 * 0.75 if proportional else -8.0) and (reward > -8.0 or not proportional)


def test_the_risk_signal_needs_a_risk_predictor():
    with pytest.raises(ValueError, match="risk head"):
        LearnedSafety(StubPredictor(120.0), HighwayConfig(), 8.0, 1, risk_threshold=0.5)
    with pytest.raises(ValueError, match="proportional"):
        LearnedSafety(StubRiskPredictor([0.5]), HighwayConfig(), 8.0, 1, proportional=True)
