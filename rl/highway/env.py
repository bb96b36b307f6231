"""Gymnasium wrappers of the batched simulator: a single env and a vector env.

Both are registered as ``safelane/Highway-v0`` (:data:`ENV_ID`) when this module is imported::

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
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from safelane.core.definitions import N_ACTIONS, collision_cause_names
from safelane.core.errors import ConfigError
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import observation_bounds
from safelane.rl.highway.responsibility import COLLISION_CAUSES
from safelane.rl.highway.sim import HighwaySim, StepResult


def _resolve_config(config: HighwayConfig | dict | None) -> HighwayConfig:
    if config is None:
        return HighwayConfig()
    if isinstance(config, HighwayConfig):
        return config
    if isinstance(config, dict):
        return HighwayConfig.from_dict(config)
    raise ConfigError(f"config must be a HighwayConfig or a dict, got {type(config).__name__}")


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
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, config: HighwayConfig | dict | None = None) -> None:
        self.config = _resolve_config(config)
        self._sim = HighwaySim(1, self.config, autoreset=False, parallel=False)
        low, high = observation_bounds(self.config)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        self._seeded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; a seed restarts this env's random stream, None continues it."""
        super().reset(seed=seed)
        if seed is not None or not self._seeded:
            stream = seed if seed is not None else int(self.np_random.integers(2**63))
            obs, states = self._sim.reset(seeds=[stream])
            self._seeded = True
        else:
            obs, states = self._sim.reset()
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
        return r.obs, r.reward, r.terminated, r.truncated, info

    def kinematics(self):
        """Raw ego and traffic kinematics (see :class:`safelane.rl.highway.sim.TrafficKinematics`)."""
        return self._sim.kinematics()


class HighwayVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` highway environments in one batched simulator (same-step autoreset).

    Args:
        num_envs: number of environments.
        config: a :class:`HighwayConfig` or its ``to_dict()`` form.
        kinematics: add raw ego/traffic kinematics (``(B, N)`` arrays, NaN-padded) to ``infos``.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, config: HighwayConfig | dict | None = None,
                 kinematics: bool = False, **_: Any) -> None:
        self.config = _resolve_config(config)
        self._sim = HighwaySim(num_envs, self.config, autoreset=True)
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
        return obs, {"state": states, "n_traffic": self._sim.n_traffic}

    def step(self, actions):
        """Step every environment; see the module docstring for autoreset."""
        r = self._sim.step(actions)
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


ENV_ID = "safelane/Highway-v0"
"""The gymnasium id of the highway (single env and ``vector_entry_point``)."""


def register_envs() -> None:
    """Register :data:`ENV_ID` with gymnasium (idempotent; runs when this module is imported)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=f"{__name__}:HighwayEnv",
                     vector_entry_point=f"{__name__}:HighwayVectorEnv", disable_env_checker=False)


register_envs()
