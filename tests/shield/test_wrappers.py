"""The shield as a gymnasium wrapper: it replaces unsafe actions, punishes them, and SB3 trains behind it."""

import gymnasium as gym
import numpy as np
import pytest

import safelane  # noqa: F401 - registers the env
from safelane.core.errors import ConfigError
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.shield.wrappers import TRAINING_PENALTY, SafetyShield

ENV_ID = "safelane/Highway-v0"


def random_rollouts(env, episodes: int, seed: int) -> dict:
    """Uniformly random actions for ``episodes`` seeded episodes; per-step info and rewards."""
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("violation", "collision", "override", "reward", "override_justified")}
    module = HandcraftedSafety(env.unwrapped.config, 10.0)
    for e in range(episodes):
        obs, info = env.reset(seed=seed + e)
        state, done = info["state"], False
        while not done:
            action = int(rng.integers(8))
            obs, reward, terminated, truncated, info = env.step(action)
            if info.get("override"):  # replaced only where the chosen action failed the module's check
                out["override_justified"].append(module.pre_action(state[None], np.array([action])).unsafe[0])
            out["violation"].append(info["rule_violation"])
            out["collision"].append(info["collision"])
            out["override"].append(info.get("override", False))
            out["reward"].append(reward)
            state, done = info["state"], terminated or truncated
    return {k: np.asarray(v) for k, v in out.items()}


def test_the_shield_cuts_a_random_policy_s_violations_and_punishes_its_overrides():
    plain = random_rollouts(gym.make(ENV_ID), 6, seed=0)
    shielded = random_rollouts(SafetyShield(gym.make(ENV_ID), penalty=TRAINING_PENALTY), 6, seed=0)
    assert shielded["override"].sum() > 0 and plain["override"].sum() == 0
    assert shielded["override_justified"].all()
    assert shielded["violation"].mean() < 0.5 * plain["violation"].mean()
    assert shielded["collision"].sum() <= plain["collision"].sum()
    assert (shielded["reward"][shielded["override"]] <= -10.0).all()


def test_by_default_it_only_shields_and_bad_arguments_are_refused():
    env = SafetyShield(gym.make(ENV_ID))
    env.reset(seed=1)
    for _ in range(30):  # accelerate into traffic: overrides, rewards the env's own
        obs, reward, terminated, truncated, info = env.step(1)
        terms = sum(info[k] for k in ("reward_speed", "reward_lane", "reward_gap", "reward_collision"))
        assert reward == pytest.approx(terms)
    assert env.overrides > 0
    config = env.unwrapped.config
    with pytest.raises(ConfigError, match="not both"):
        SafetyShield(gym.make(ENV_ID), shield=HandcraftedSafety(config), module=HandcraftedSafety(config))
    with pytest.raises(ConfigError, match="penalty must be >= 0 or None, got -1"):
        SafetyShield(gym.make(ENV_ID), penalty=-1)
    with pytest.raises(ConfigError, match="wraps safelane/Highway-v0"):
        SafetyShield(gym.make("CartPole-v1"))
    with pytest.raises(gym.error.ResetNeeded):
        SafetyShield(gym.make(ENV_ID)).step(0)


def test_stable_baselines3_dqn_trains_behind_the_shield():
    sb3 = pytest.importorskip("stable_baselines3")
    env = SafetyShield(gym.make(ENV_ID), penalty=TRAINING_PENALTY)
    model = sb3.DQN("MlpPolicy", env, learning_starts=64, batch_size=32, buffer_size=1000, train_freq=4,
                    exploration_initial_eps=1.0, policy_kwargs={"net_arch": [100, 100]}, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.q_net.parameters()]
    model.learn(total_timesteps=600)
    assert model.num_timesteps == 600 and env.overrides > 0  # it explored into the shield and learned
    assert any(not np.array_equal(a.numpy(), b.detach().numpy())
               for a, b in zip(before, model.q_net.parameters(), strict=True))
