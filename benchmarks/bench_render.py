"""Render cost: safelane's rgb_array frame vs highway-env's, and what RecordVideo adds per frame.

Side by side in one run, on the same 600 x 150 frame size, 10 traffic vehicles on 3 lanes:

* ``render()`` alone (median ms per frame over --frames frames, --repeats times): safelane's numpy
  renderer vs highway-env's pygame renderer (offscreen, ``SDL_VIDEODRIVER=dummy``);
* a step + render, a whole ``RecordVideo`` episode (steps, rendering, MP4 encoding through
  moviepy) per frame, and the H.264 encoding alone (imageio-ffmpeg, as ``safelane record``), for
  safelane.

    python benchmarks/bench_render.py [--frames 300] [--repeats 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import safelane.rl.highway.env  # noqa: E402,F401  (registers safelane/Highway-v0)
from safelane.core.provenance import cpu_model  # noqa: E402

CONFIG = {"traffic": {"count_min": 10, "count_max": 10}}


def ms_per(call, n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        call()
    return (time.perf_counter() - start) / n * 1e3


def safelane_render(frames: int) -> float:
    env = gym.make("safelane/Highway-v0", render_mode="rgb_array", config=CONFIG)
    env.reset(seed=0)
    for _ in range(5):
        env.step(0)
    assert env.render().shape == (150, 600, 3)
    return ms_per(env.render, frames)


def safelane_step_render(frames: int) -> float:
    env = gym.make("safelane/Highway-v0", render_mode="rgb_array", config=CONFIG)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step() -> None:
        _, _, terminated, truncated, _ = env.step(int(rng.integers(0, 8)))
        env.render()
        if terminated or truncated:
            env.reset()

    return ms_per(step, frames)


def safelane_record_video(frames: int) -> float:
    env = gym.make("safelane/Highway-v0", render_mode="rgb_array",
                   config={**CONFIG, "episode_steps": frames})
    with tempfile.TemporaryDirectory() as folder:
        env = gym.wrappers.RecordVideo(env, os.path.join(folder, "videos"), episode_trigger=lambda e: True,
                                       disable_logger=True)
        start = time.perf_counter()
        env.reset(seed=0)
        n, done = 1, False
        while not done:
            _, _, terminated, truncated, _ = env.step(0)
            n, done = n + 1, terminated or truncated
        env.close()
        return (time.perf_counter() - start) / n * 1e3


def mp4_encode(frames: int) -> float:
    """Encoding alone: the frames of one episode written as H.264 (what RecordVideo's file costs)."""
    from pathlib import Path

    from safelane.training.record import write_video

    env = gym.make("safelane/Highway-v0", render_mode="rgb_array", config=CONFIG)
    env.reset(seed=0)
    images = []
    for _ in range(frames):
        _, _, terminated, truncated, _ = env.step(0)
        images.append(env.render())
        if terminated or truncated:
            env.reset()
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        write_video(images, Path(folder) / "x.mp4", fps=4.0)
        return (time.perf_counter() - start) / frames * 1e3


def highway_env_render(frames: int) -> float | None:
    try:
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gym.make("highway-fast-v0", render_mode="rgb_array", config={
        "lanes_count": 3, "vehicles_count": 10, "screen_width": 600, "screen_height": 150})
    env.reset(seed=0)
    for _ in range(5):
        env.step(1)
    assert env.render().shape[:2] == (150, 600)
    return ms_per(env.render, frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    cases = {"safelane render": safelane_render, "safelane step + render": safelane_step_render,
             "safelane RecordVideo (step + render + MP4)": safelane_record_video,
             "MP4 encoding alone (imageio-ffmpeg, H.264)": mp4_encode,
             "highway-env render (pygame)": highway_env_render}
    results = {}
    for name, case in cases.items():
        runs = [case(args.frames) for _ in range(args.repeats)]
        results[name] = None if runs[0] is None else statistics.median(runs)
        shown = "not installed" if results[name] is None else f"{results[name]:.3f} ms/frame"
        print(f"{name}: {shown} (median of {args.repeats})", flush=True)
    base, peer = results["safelane render"], results["highway-env render (pygame)"]
    if peer:
        print(f"highway-env / safelane per frame: {peer / base:.1f}x")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"cpu": cpu_model(), "frames": args.frames,
                       "repeats": args.repeats, "ms_per_frame": results}, fh, indent=2)


if __name__ == "__main__":
    main()
