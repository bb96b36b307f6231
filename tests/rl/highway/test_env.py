"""Gymnasium single and vector envs: registration, check_env, autoreset, determinism, equivalence."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from safelane.core.errors import ActionError, EnvStateError
from safelane.rl.highway.env import ENV_ID, HighwayEnv, HighwayVectorEnv
from safelane.rl.highway.sim import HighwaySim


def test_single_env_passes_check_env_headless_with_its_render_check(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = gym.make(ENV_ID)
    assert env.metadata["render_modes"] == ["rgb_array"]
    check_env(env.unwrapped)
    monkeypatch.setenv("DISPLAY", ":0")  # where there is a display, a window is offered too
    assert gym.make(ENV_ID).metadata["render_modes"] == ["rgb_array", "human"]


def test_actions_have_names_in_the_metadata_and_the_atari_method():
    from safelane.core.definitions import ACTION_NAMES, Action

    env = gym.make(ENV_ID)
    assert env.unwrapped.get_action_meanings() == env.metadata["action_names"] == list(ACTION_NAMES)
    assert ACTION_NAMES[Action.HARD_BRAKE] == "hard_brake" and len(ACTION_NAMES) == env.action_space.n


def test_the_spec_s_time_limit_and_configs_of_other_lengths():
    def length(env) -> int:
        env.reset(seed=0)
        steps, ended = 0, False
        while not ended:
            _, _, terminated, truncated, _ = env.step(0)
            steps, ended = steps + 1, terminated or truncated
        assert not terminated  # maintain on this seed's road never collides: the length is the limit
        return steps

    assert gym.make(ENV_ID).spec.max_episode_steps == 200
    assert length(gym.make(ENV_ID, config={"episode_steps": 300}, max_episode_steps=300)) == 300
    assert length(gym.make(ENV_ID, config={"episode_steps": 300})) == 200  # gymnasium's TimeLimit
    assert length(gym.make(ENV_ID, config={"episode_steps": 5})) == 5  # shorter ones end by themselves
    for limit, want in ((None, 200), (300, 300)):  # the vector entry point truncates as TimeLimit does
        kwargs = {} if limit is None else {"max_episode_steps": limit}
        envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                            config={"episode_steps": 300}, **kwargs)
        assert envs.unwrapped.config.episode_steps == want


def test_make_vec_returns_batched_simulator():
    envs = gym.make_vec(ENV_ID, num_envs=1024, vectorization_mode="vector_entry_point")
    assert isinstance(envs, HighwayVectorEnv)
    obs, info = envs.reset(seed=3)
    assert obs.shape == (1024, 20) and obs.dtype == np.float32
    assert envs.single_observation_space.shape == (20,)
    assert envs.single_action_space.n == 8
    obs2, rewards, terms, truncs, infos = envs.step(envs.action_space.sample())
    assert rewards.shape == terms.shape == truncs.shape == (1024,)
    assert envs.observation_space.contains(obs2)
    assert infos["state"].shape == (1024, 20)


def test_vector_env_same_step_autoreset():
    envs = HighwayVectorEnv(num_envs=4, kinematics=True)
    envs.reset(seed=0)
    endings = 0
    for _ in range(envs.config.episode_steps + 1):
        obs, _, terms, truncs, infos = envs.step(np.zeros(4, dtype=np.int64))
        ended = terms | truncs
        assert not (terms & truncs).any()
        if not ended.any():
            assert "final_obs" not in infos
            continue
        endings += int(ended.sum())
        np.testing.assert_array_equal(infos["_final_obs"], ended)
        # the returned observation starts a new episode; the last one of the old is kept apart
        assert not np.array_equal(obs[ended], infos["final_obs"][ended])
        assert np.allclose(infos["final_state"][ended, 1],
                           22.0 + 10.0 * infos["final_obs"][ended, 1], atol=1e-4)
    assert endings >= 4
    assert infos["traffic_dx"].shape[0] == 4


def test_returned_arrays_are_copies():
    envs = HighwayVectorEnv(num_envs=2)
    obs, _ = envs.reset(seed=0)
    keep = obs.copy()
    obs2, *_ = envs.step(np.zeros(2, dtype=np.int64))
    assert np.array_equal(obs, keep)
    obs2[:] = 99.0
    obs3, *_ = envs.step(np.zeros(2, dtype=np.int64))
    assert not np.any(obs3 == 99.0)


def rollout(sim, actions):
    out = []
    for a in actions:
        r = sim.step(a)
        out.append((r.states, r.rewards, r.terminations, r.truncations))
    return out


def test_same_seed_same_trajectory():
    actions = np.random.default_rng(1).integers(0, 8, (300, 8))
    runs = []
    for _ in range(2):
        sim = HighwaySim(8)
        sim.reset(seeds=range(100, 108))
        runs.append(rollout(sim, actions))
    for a, b in zip(*runs, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_batch_equals_single_envs_and_threads_do_not_matter():
    B = 70  # above the parallel threshold
    actions = np.random.default_rng(2).integers(0, 8, (250, B))
    batch = HighwaySim(B, parallel=True)
    batch.reset(seeds=range(B))
    serial = HighwaySim(B, parallel=False)
    serial.reset(seeds=range(B))
    batched, serial_run = rollout(batch, actions), rollout(serial, actions)
    for b in (0, 17, 69):
        single = HighwaySim(1)
        single.reset(seeds=[b])
        alone = rollout(single, actions[:, b:b + 1])
        for t in range(len(actions)):
            np.testing.assert_array_equal(batched[t][0][b], alone[t][0][0])
            np.testing.assert_array_equal(batched[t][1][b], alone[t][1][0])
    for x, y in zip(batched, serial_run, strict=True):
        np.testing.assert_array_equal(x[0], y[0])


def test_gym_single_env_matches_vector_env():
    env = HighwayEnv()
    envs = HighwayVectorEnv(num_envs=1)
    obs_a, _ = env.reset(seed=5)
    obs_b, _ = envs.reset(seed=5)
    np.testing.assert_array_equal(obs_a, obs_b[0])
    rng = np.random.default_rng(0)
    for _ in range(150):
        a = int(rng.integers(8))
        obs_a, r_a, term_a, trunc_a, _ = env.step(a)
        obs_b, r_b, term_b, trunc_b, infos = envs.step(np.array([a]))
        if term_a or trunc_a:
            np.testing.assert_array_equal(obs_a, infos["final_obs"][0])
            obs_a, _ = env.reset()
        np.testing.assert_array_equal(obs_a, obs_b[0])
        assert r_a == r_b[0] and term_a == term_b[0] and trunc_a == trunc_b[0]


def test_single_env_refuses_step_after_end():
    env = HighwayEnv()
    env.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(0)
        done = term or trunc
    with pytest.raises(EnvStateError):
        env.step(0)


@pytest.mark.parametrize("bad", [8, -1, 2.5, np.nan, np.array([0, 1]), "3", True])
def test_single_env_rejects_bad_actions(bad):
    env = HighwayEnv()
    env.reset(seed=0)
    with pytest.raises(ActionError):
        env.step(bad)


@pytest.mark.parametrize("bad", [np.zeros(3, dtype=np.int64), np.zeros((4, 1), dtype=np.int64),
                                 np.array([0, 1, 2, 9]), np.array([0.0, 1.0, np.nan, 2.0]),
                                 np.array([0, 1, 2, 3], dtype=np.float32) + 0.5])
def test_vector_env_rejects_bad_actions(bad):
    envs = HighwayVectorEnv(num_envs=4)
    envs.reset(seed=0)
    with pytest.raises(ActionError):
        envs.step(bad)


def test_integral_float_actions_are_accepted():
    envs = HighwayVectorEnv(num_envs=2)
    envs.reset(seed=0)
    envs.step(np.array([1.0, 7.0]))


def test_stable_baselines3_dqn_trains_on_env():
    sb3 = pytest.importorskip("stable_baselines3")
    env = gym.make(ENV_ID)
    model = sb3.DQN("MlpPolicy", env, learning_starts=64, batch_size=32, buffer_size=1000,
                    train_freq=4, policy_kwargs={"net_arch": [100, 100]}, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.q_net.parameters()]
    model.learn(total_timesteps=600)
    assert model.num_timesteps == 600 and model._n_updates >= (600 - 64) // 4
    after = [p.detach().numpy() for p in model.q_net.parameters()]
    assert any(not np.array_equal(a.numpy(), b) for a, b in zip(before, after, strict=True))
    obs, _ = env.reset(seed=0)
    ended, steps = False, 0
    while not ended:  # the trained greedy policy drives a whole episode through the standard API
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(int(action))
        assert np.isfinite(reward) and env.observation_space.contains(obs)
        ended, steps = terminated or truncated, steps + 1
    assert 1 <= steps <= 200
