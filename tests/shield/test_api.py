"""The shield from public names only: an SB3 model as the oracle's policy and as the Q-values of ties."""

import gymnasium as gym
import numpy as np
import pytest

import safelane
from safelane.core.errors import ConfigError, UserCodeError


class FlatRisk:
    """Every candidate equally risky: every step is flagged, and every choice is a tie."""

    name, horizon, history = "flat", 3, 1

    def risk(self, query, candidates):
        return np.full(np.shape(candidates), 0.5)


@pytest.fixture(scope="module")
def model():
    sb3 = pytest.importorskip("stable_baselines3")
    dqn = sb3.DQN("MlpPolicy", gym.make(safelane.ENV_ID), learning_starts=32, batch_size=16, buffer_size=500,
                  policy_kwargs={"net_arch": [32]}, seed=0, device="cpu")
    dqn.learn(total_timesteps=100)
    return dqn


def test_ties_go_to_the_sb3_model_s_q_values(model):
    module = safelane.PredictiveShield(FlatRisk(), threshold=0.0, q_values=model)
    env = safelane.SafetyShield(gym.make(safelane.ENV_ID), shield=module)
    obs, info = env.reset(seed=3)
    for _ in range(40):
        greedy = int(model.predict(obs, deterministic=True)[0])
        chosen = 6 if greedy != 6 else 7  # never the model's own choice
        obs, reward, terminated, truncated, info = env.step(chosen)
        assert info["override"] and info["policy_action"] == chosen and info["action"] == greedy
        if terminated or truncated:
            break
    assert module.flagged == env.overrides > 0


def test_the_oracle_rolls_the_sb3_model_behind_the_handcrafted_shield(model):
    config = safelane.HighwayConfig()
    calls = []

    class Counted:
        def predict(self, obs, deterministic=True):
            calls.append(len(obs))
            return model.predict(obs, deterministic=deterministic)

    source = safelane.risk_source("oracle:2", policy=Counted(), horizon=3)
    module = safelane.PredictiveShield(source, threshold=0.3, base=safelane.HandcraftedSafety(config),
                                       q_values=model)
    env = safelane.SafetyShield(gym.make(safelane.ENV_ID), shield=module)
    obs, info = env.reset(seed=0)
    returns = 0.0
    for _ in range(60):
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        returns += reward
        if terminated or truncated:
            break
    assert calls and max(calls) == 2 * 8  # 2 copies of each of 8 candidates, one batch per rolled step
    assert module.flagged >= 0 and np.isfinite(returns)


def test_policies_and_q_values_are_checked_in_one_line():
    with pytest.raises(ConfigError, match="must have act"):
        safelane.as_policy(3)
    bad = safelane.as_policy(lambda obs: np.full(len(obs), 9))
    with pytest.raises(UserCodeError, match="must return 2 integer actions in 0..7"):
        bad.act(np.zeros((2, 20), np.float32), np.zeros((2, 20)))
    shield = safelane.PredictiveShield(FlatRisk(), 0.0, q_values=lambda obs: np.zeros((len(obs), 3)))
    with pytest.raises(UserCodeError, match=r"q_values must return finite values of shape \(1, 8\)"):
        shield.pre_action(np.zeros((1, 20)), np.array([0]))
    with pytest.raises(ConfigError, match="preference or q_values"):
        safelane.PredictiveShield(FlatRisk(), 0.0, preference=lambda s, r: s, q_values=lambda obs: obs)
    with pytest.raises(ConfigError, match="oracle:2 needs the behaviour policy"):
        safelane.risk_source("oracle:2")
