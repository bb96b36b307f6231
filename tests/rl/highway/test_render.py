"""Rendering: pixels of a hand-built scene, the env's render modes, RecordVideo, unknown keywords."""

import gymnasium as gym
import numpy as np
import pytest

import safelane.rl.highway.env  # noqa: F401 - registers the env
from safelane.core.errors import ConfigError
from safelane.core.scene import ROLE_COLORS, TRAFFIC, build_scene
from safelane.rl.highway.render import BACKGROUND, View, render_scene

ENV_ID = "safelane/Highway-v0"


def rgb(role):
    return tuple(int(c * 255) for c in ROLE_COLORS[role][:3])


def test_a_hand_built_scene_puts_ego_and_vehicles_at_their_pixels():
    view = View(width_px=600, height_px=150, scale_px_per_m=5.0, ego_at=1 / 3)
    scene = build_scene(0.0, [20.0, -30.0], [3.6, 7.2])      # lanes centred at 0, 3.6, 7.2: road centre 3.6
    frame = render_scene(scene, view)
    assert frame.shape == (150, 600, 3) and frame.dtype == np.uint8
    # ego: x 0 -> column 200, y 0 -> row 75 + 3.6 * 5 = 93
    assert tuple(frame[93, 200]) == rgb(0)
    assert tuple(frame[75, 200 + 100]) == rgb(TRAFFIC)       # 20 m ahead, centre lane
    assert tuple(frame[57, 200 - 150]) == rgb(TRAFFIC)       # 30 m behind, left lane (top)
    assert tuple(frame[93, 200 + 40]) != rgb(0)             # 8 m ahead of the ego: not a vehicle
    assert tuple(frame[5, 5]) == BACKGROUND                  # off the road


def test_a_collision_draws_a_red_border():
    frame = render_scene(build_scene(0.0, [3.0], [0.0], collision=True, collision_vehicle=0))
    assert tuple(frame[0, 300]) == tuple(frame[149, 10]) == rgb(3)


def test_rgb_array_on_the_single_and_the_vector_env():
    env = gym.make(ENV_ID, render_mode="rgb_array")
    assert env.metadata["render_fps"] == 1.0 and "rgb_array" in env.metadata["render_modes"]
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (150, 600, 3)
    envs = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", render_mode="rgb_array")
    envs.reset(seed=0)
    envs.step(np.zeros(3, dtype=np.int64))
    frames = envs.render()
    assert len(frames) == 3 and all(f.shape == (150, 600, 3) for f in frames)


def test_record_video_writes_a_playable_file_per_episode(tmp_path):
    import imageio.v2 as imageio

    env = gym.make(ENV_ID, render_mode="rgb_array", config={"episode_steps": 12})
    env = gym.wrappers.RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda e: True,
                                   disable_logger=True)
    steps = []
    for episode in range(2):
        env.reset(seed=episode)
        n, done = 0, False
        while not done:
            _, _, terminated, truncated, _ = env.step(0)
            n, done = n + 1, terminated or truncated
        steps.append(n)
    env.close()
    videos = sorted((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 2
    for path, n in zip(videos, steps, strict=True):
        reader = imageio.get_reader(path)
        frames = [f for f in reader]
        assert len(frames) == n + 1 and frames[0].shape[:2] == (150, 600)   # the reset frame and each step


@pytest.mark.parametrize(("make", "message"), [
    (lambda: gym.make(ENV_ID, kinematic=True), "unknown keyword 'kinematic'"),
    (lambda: gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", kinematic=True),
     "did you mean 'kinematics'"),
    (lambda: gym.make(ENV_ID, render_mode="ascii"), "render_mode must be one of"),
])
def test_bad_keywords_are_refused_in_one_line(make, message):
    with pytest.raises(ConfigError, match=message) as info:
        make()
    assert "\n" not in str(info.value)


def test_human_mode_needs_a_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ConfigError, match="needs a display"):
        safelane.rl.highway.env.HighwayEnv(render_mode="human")
    with pytest.raises(ConfigError, match="needs a display"):
        safelane.rl.highway.env.HighwayVectorEnv(2, render_mode="human")
