"""Gymnasium wrappers of the batched simulator: a single env and a vector env.

Both are registered as ``safelane/Highway-v0`` (:data:`ENV_ID`) by ``import safelane``
(:mod:`safelane.core.registration`; importing this module registers them too)::

    env = gymnasium.make("safelane/Highway-v0")
    envs = gymnasium.make_vec("safelane/Highway-v0", num_envs=1024,
                              vectorization_mode="vector_entry_point")

The vector env autoresets in the same step (``AutoresetMode.SAME_STEP``): when an episode ends, the
returned observation already starts the next episode and ``infos["final_obs"]`` (masked by
``infos["_final_obs"]``) holds the last observation of the one that ended.

Besides the reward terms, every step's info has ``cost`` (the safety-gymnasium convention: 1 for a
static-rule violation, see :class:`~safelane.rl.highway.config.CostConfig`), ``collision_cause``
(a name of :data:`~safelane.rl.highway.responsibility.COLLISION_CAUSES`, ``"none"`` without a
collision) and ``ego_responsible`` (the ego is responsible for the collision by RSS).

Both take ``config=`` (a :class:`~safelane.rl.highway.config.HighwayConfig` or its ``to_dict()``
form) and ``render_mode=``: ``"rgb_array"`` makes ``render()`` return the top-down frame of
:mod:`safelane.rl.highway.render` (a tuple of frames, one per env, for the vector env), which is
what ``gymnasium.wrappers.RecordVideo`` records; ``"human"`` shows it in a window (a display is
needed). Unknown keywords are refused with :class:`~safelane.core.errors.ConfigError`::

    env = gymnasium.make("safelane/Highway-v0", render_mode="rgb_array",
                         config={"traffic": {"count_min": 10, "count_max": 10}})
"""

from __future__ import annotations

import difflib
import os
from dataclasses import replace
from typing import Any, Final

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from safelane.core.definitions import ACTION_NAMES, COLLISION_CAUSES, N_ACTIONS, collision_cause_names
from safelane.core.errors import ConfigError
from safelane.core.registration import ENV_ID, register  # noqa: F401  (ENV_ID: re-exported)
from safelane.core.scene import Scene, build_scene
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import observation_bounds
from safelane.rl.highway.sim import HighwaySim, StepResult, TrafficKinematics


def _resolve_config(config: HighwayConfig | dict | None) -> HighwayConfig:
    if config is None:
        return HighwayConfig()
    if isinstance(config, HighwayConfig):
        return config
    if isinstance(config, dict):
        return HighwayConfig.from_dict(config)
    raise ConfigError(f"config must be a HighwayConfig or a dict, got {type(config).__name__}")


RENDER_MODES: Final = ("rgb_array", "human")
"""The render modes of both envs (``human`` needs a display)."""


def _has_display() -> bool:
    return os.name == "nt" or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def available_render_modes() -> list[str]:
    """The render modes this machine can use: ``rgb_array``, and ``human`` where there is a display.

    An env's ``metadata["render_modes"]`` lists these, so gymnasium's ``check_env`` passes headless.
    """
    return [m for m in RENDER_MODES if m != "human" or _has_display()]


def _refuse_unknown(cls: type, unknown: dict[str, Any], known: tuple[str, ...]) -> None:
    """Raise :class:`ConfigError` naming the first unknown keyword (and the nearest known one)."""
    if not unknown:
        return
    name = sorted(unknown)[0]
    near = difflib.get_close_matches(name, known, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    raise ConfigError(f"{cls.__name__} got an unknown keyword {name!r}{hint}; it takes {', '.join(known)}")


def _check_render_mode(mode: str | None) -> str | None:
    if mode is not None and mode not in RENDER_MODES:
        raise ConfigError(f"render_mode must be one of {', '.join(RENDER_MODES)} or None, got {mode!r}")
    if mode == "human" and not _has_display():
        raise ConfigError("render_mode='human' needs a display (DISPLAY is not set); use 'rgb_array' "
                          "and gymnasium.wrappers.RecordVideo, or `safelane record`")
    return mode


def env_scene(kin: TrafficKinematics, states: np.ndarray, config: HighwayConfig, i: int, collision: bool,
              vehicle: int, ghosts_m: np.ndarray | None = None, ghost_tracks: tuple = (),
              caption: str = "") -> Scene:
    """The :class:`~safelane.core.scene.Scene` of environment ``i``.

    Args:
        kin: the simulator's :meth:`~safelane.rl.highway.sim.HighwaySim.kinematics`.
        states: its physical states ``(B, 20)``.
        config: its configuration.
        i: the environment.
        collision: the step ends in a collision.
        vehicle: the traffic vehicle hit (-1: none).
        ghosts_m: predicted positions ``(P, 2)`` to draw as ghosts.
        ghost_tracks: predicted futures per vehicle (``core.scene.future_tracks``), drawn as fading trails.
        caption: a line of text for the frame's corner.
    """
    return build_scene(float(kin.ego_y_m[i]), kin.dx_m[i], kin.y_m[i], lane_width_m=config.lane_width_m,
                       n_lanes=config.n_lanes, collision=collision, collision_vehicle=vehicle,
                       state=states[i], rule=(config.rule.front_time_s, config.rule.front_gap_m),
                       range_m=config.sensing_range_m, ghosts_m=ghosts_m, ghost_tracks=tuple(ghost_tracks),
                       caption=caption)


class _HumanWindow:
    """A matplotlib window that shows frames at the env's frame rate."""

    def __init__(self, fps: float) -> None:
        import matplotlib.pyplot as plt

        self._plt, self._pause_s, self._image = plt, 1.0 / fps, None

    def show(self, frame: np.ndarray) -> None:
        """Draw ``frame`` (opening the window on the first) and wait one frame period."""
        if self._image is None:
            _, ax = self._plt.subplots(figsize=(frame.shape[1] / 100, frame.shape[0] / 100))
            ax.set_axis_off()
            self._image = ax.imshow(frame)
        else:
            self._image.set_data(frame)
        self._plt.pause(self._pause_s)

    def close(self) -> None:
        """Close the window."""
        if self._image is not None:
            self._plt.close(self._image.figure)
            self._image = None


def _step_info(result: StepResult, n_traffic: np.ndarray) -> dict[str, np.ndarray]:
    speed, lane, gap, collision = result.reward_terms.T
    return {
        "state": result.states, "collision": result.collisions,
        "rule_violation": result.rule_violations, "lane_change": result.lane_changes,
        "n_traffic": n_traffic, "reward_speed": speed, "reward_lane": lane, "reward_gap": gap,
        "reward_collision": collision, "cost": result.costs,
        "collision_cause": collision_cause_names(result.collision_causes),
        "ego_responsible": result.ego_responsible,
    }


class HighwayEnv(gym.Env):
    """One highway environment (a batch of one) with the standard gymnasium API.

    Args:
        config: a :class:`HighwayConfig` or its ``to_dict()`` form; defaults to :class:`HighwayConfig` ().
        render_mode: ``"rgb_array"`` (:meth:`render` returns the frame), ``"human"`` (a window; needs
            a display) or None.
    """

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES), "render_fps": 1,
                                "action_names": list(ACTION_NAMES)}

    def __init__(self, config: HighwayConfig | dict | None = None, render_mode: str | None = None,
                 **unknown: Any) -> None:
        _refuse_unknown(type(self), unknown, ("config", "render_mode"))
        self.render_mode = _check_render_mode(render_mode)
        self.config = _resolve_config(config)
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.config.dt_s,
                         "render_modes": available_render_modes()}
        self._window: _HumanWindow | None = None
        self._collision = (False, -1)
        self.ghosts_m: np.ndarray | None = None
        """Predicted positions ``(P, 2)`` in the ego frame drawn as ghosts by :meth:`render` (or None)."""
        self.ghost_tracks: tuple = ()
        """Predicted futures per vehicle (``core.scene.future_tracks``) drawn as fading trails."""
        self.caption = ""
        """A line of text :meth:`render` draws in the frame's corner ("" for none)."""
        self._sim = HighwaySim(1, self.config, autoreset=False, parallel=False)
        low, high = observation_bounds(self.config)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        self._seeded = False

    @property
    def sim(self) -> HighwaySim:
        """The one-environment simulator behind this env (the oracle clones it; step the env, not it)."""
        return self._sim

    def get_action_meanings(self) -> list[str]:
        """The name of each action, by index (as Atari envs name theirs): ``ACTION_NAMES``."""
        return list(ACTION_NAMES)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; a seed restarts this env's random stream, None continues it."""
        super().reset(seed=seed)
        if seed is not None or not self._seeded:
            stream = seed if seed is not None else int(self.np_random.integers(2**63))
            obs, states = self._sim.reset(seeds=[stream])
            self._seeded = True
        else:
            obs, states = self._sim.reset()
        self._collision, self.ghosts_m, self.ghost_tracks, self.caption = (False, -1), None, (), ""
        if self.render_mode == "human":
            self.render()
        return obs[0], {"state": states[0], "n_traffic": int(self._sim.n_traffic[0])}

    def step(self, action):
        """Apply one action in 0..7; returns ``(obs, reward, terminated, truncated, info)``."""
        r = self._sim.step_single(action)
        speed, lane, gap, collision = r.reward_terms
        info = {
            "state": r.state, "collision": r.collision, "rule_violation": r.rule_violation,
            "lane_change": r.lane_change, "reward_speed": speed, "reward_lane": lane,
            "reward_gap": gap, "reward_collision": collision, "cost": r.cost,
            "collision_cause": COLLISION_CAUSES[r.collision_cause], "ego_responsible": r.ego_responsible,
        }
        self._collision = (r.collision, r.collision_vehicle)
        if self.render_mode == "human":
            self.render()
        return r.obs, r.reward, r.terminated, r.truncated, info

    def scene(self) -> Scene:
        """What :meth:`render` draws: the current step as a :class:`~safelane.core.scene.Scene`."""
        return env_scene(self._sim.kinematics(), self._sim.current()[1], self.config, 0, *self._collision,
                         ghosts_m=self.ghosts_m, ghost_tracks=self.ghost_tracks, caption=self.caption)

    def render(self) -> np.ndarray | None:
        """The current frame (``rgb_array``: a ``(150, 600, 3)`` uint8 array); a window for ``human``."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        from safelane.rl.highway.render import render_scene

        frame = render_scene(self.scene())
        if self.render_mode == "rgb_array":
            return frame
        if self._window is None:
            self._window = _HumanWindow(self.metadata["render_fps"])
        self._window.show(frame)
        return None

    def close(self) -> None:
        """Close the ``human`` window, if any."""
        if self._window is not None:
            self._window.close()
            self._window = None

    def kinematics(self):
        """Raw ego and traffic kinematics (see :class:`safelane.rl.highway.sim.TrafficKinematics`)."""
        return self._sim.kinematics()


class HighwayVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` highway environments in one batched simulator (same-step autoreset).

    Args:
        num_envs: number of environments.
        config: a :class:`HighwayConfig` or its ``to_dict()`` form.
        kinematics: add raw ego/traffic kinematics (``(B, N)`` arrays, NaN-padded) to ``infos``.
        render_mode: ``"rgb_array"`` (``render()`` returns one frame per env), ``"human"`` (a window
            showing environment 0; needs a display) or None.
        max_episode_steps: truncate episodes at this many steps if that is fewer than the config's
            (``make_vec`` passes the spec's, 200, as gymnasium's ``TimeLimit`` does for the single env).
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": list(RENDER_MODES),
                                "render_fps": 1, "action_names": list(ACTION_NAMES)}

    def __init__(self, num_envs: int = 1, config: HighwayConfig | dict | None = None,
                 kinematics: bool = False, render_mode: str | None = None,
                 max_episode_steps: int | None = None, **unknown: Any) -> None:
        _refuse_unknown(type(self), unknown, ("num_envs", "config", "kinematics", "render_mode",
                                              "max_episode_steps"))
        self.render_mode = _check_render_mode(render_mode)
        self._window: _HumanWindow | None = None
        self.config = _resolve_config(config)
        if max_episode_steps is not None and max_episode_steps < self.config.episode_steps:
            # gymnasium's make_vec passes the spec's limit here (there is no TimeLimit wrapper around
            # a vector entry point): it truncates episodes as TimeLimit does the single env's
            self.config = replace(self.config, episode_steps=int(max_episode_steps))
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.config.dt_s,
                         "render_modes": available_render_modes()}
        self._sim = HighwaySim(num_envs, self.config, autoreset=True)
        self._collisions: tuple[np.ndarray, np.ndarray | None] = (
            np.zeros(self._sim.num_envs, dtype=bool), None)
        self.num_envs = self._sim.num_envs
        self._kinematics = kinematics
        low, high = observation_bounds(self.config)
        self.single_observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.single_action_space = gym.spaces.Discrete(N_ACTIONS)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._seeded = False

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset all environments (or ``options["reset_mask"]``); an int seed gives env i seed+i."""
        if seed is not None or not self._seeded:
            if seed is None:
                seed = int(np.random.SeedSequence().generate_state(1, dtype=np.uint64)[0] >> 1)
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else seed
            self._seeded = True
        else:
            seeds = None
        mask = None if options is None else options.get("reset_mask")
        obs, states = self._sim.reset(seeds=seeds, mask=mask)
        self._collisions = (np.zeros(self.num_envs, dtype=bool), None)
        return obs, {"state": states, "n_traffic": self._sim.n_traffic}

    def step(self, actions):
        """Step every environment; see the module docstring for autoreset."""
        r = self._sim.step(actions)
        self._collisions = (r.collisions & ~(r.terminations | r.truncations), r.collision_vehicles)
        infos = _step_info(r, self._sim.n_traffic)
        ended = r.terminations | r.truncations
        if ended.any():
            infos["final_obs"] = r.final_obs
            infos["_final_obs"] = ended
            infos["final_state"] = r.final_states
        if self._kinematics:
            kin = self._sim.kinematics()
            infos.update(ego_y=kin.ego_y_m, ego_v=kin.ego_v_mps, traffic_dx=kin.dx_m,
                         traffic_y=kin.y_m, traffic_v=kin.v_mps)
        return r.obs, r.rewards, r.terminations, r.truncations, infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One ``(150, 600, 3)`` uint8 frame per env (``rgb_array``); ``human`` shows env 0's."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        from safelane.rl.highway.render import render_scene

        hit, vehicles = self._collisions
        kin, states = self._sim.kinematics(), self._sim.current()[1]
        shown = range(self.num_envs) if self.render_mode == "rgb_array" else range(1)
        frames = tuple(render_scene(env_scene(kin, states, self.config, i, bool(hit[i]),
                                              -1 if vehicles is None else int(vehicles[i]))) for i in shown)
        if self.render_mode == "rgb_array":
            return frames
        if self._window is None:
            self._window = _HumanWindow(self.metadata["render_fps"])
        self._window.show(frames[0])
        return None

    def close_extras(self, **kwargs: Any) -> None:
        """Close the ``human`` window, if any."""
        if self._window is not None:
            self._window.close()
            self._window = None


def register_envs() -> None:
    """Register :data:`ENV_ID` with gymnasium (idempotent; runs when this module is imported)."""
    register(gym)


register_envs()
