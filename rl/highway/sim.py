"""The batched highway simulator: ``num_envs`` environments stepped in lockstep on arrays.

:class:`HighwaySim` owns the arrays and calls the numba kernels of :mod:`safelane.rl.highway.kernel`. Every
environment has its own seed and random stream, so a trajectory depends only on its seed and
actions, not on the batch size or the number of threads. Returned arrays are copies.

>>> sim = HighwaySim(num_envs=2)
>>> obs, states = sim.reset(seeds=[0, 1])
>>> result = sim.step(np.zeros(2, dtype=np.int64))
>>> result.obs.shape, result.rewards.shape
((2, 20), (2,))
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from safelane.core.definitions import N_ACTIONS, STATE_DIM
from safelane.core.errors import ActionError, ConfigError, EnvStateError
from safelane.rl.highway import kernel as K
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.observation import normalize_states, observation_affine
from safelane.rl.highway.rng import seed_state

PARALLEL_MIN_ENVS = 64
"""Batches at least this large are stepped on all of numba's threads; smaller ones on one thread."""


class StepResult(NamedTuple):
    """What one batched step returns (every array has ``num_envs`` rows; all are copies)."""

    obs: np.ndarray
    """Normalized observations after the step, ``(B, 20) float32`` (the reset ones where autoreset)."""
    states: np.ndarray
    """Physical affordance indicators matching ``obs``, ``(B, 20) float64``."""
    rewards: np.ndarray
    """Total reward, ``(B,) float64``."""
    reward_terms: np.ndarray
    """The terms of :data:`safelane.rl.highway.reward.REWARD_TERMS`, ``(B, 4) float64``."""
    terminations: np.ndarray
    """A collision ended the episode, ``(B,) bool``."""
    truncations: np.ndarray
    """The time limit ended the episode (never together with a termination), ``(B,) bool``."""
    collisions: np.ndarray
    """The ego collided this step, ``(B,) bool``."""
    rule_violations: np.ndarray
    """The static safety rule fails for the front vehicle in the ego lane after the step."""
    lane_changes: np.ndarray
    """The ego's lane index changed this step."""
    costs: np.ndarray
    """The step's cost (``config.cost``: the rule violation, plus collisions if configured), ``(B,)``."""
    collision_causes: np.ndarray
    """Class of this step's collision, an index into
    :data:`~safelane.rl.highway.responsibility.COLLISION_CAUSES` (0 = none), ``(B,) int64``."""
    ego_responsible: np.ndarray
    """The ego is responsible for this step's collision by RSS (False without one), ``(B,) bool``."""
    collision_vehicles: np.ndarray
    """Index of the traffic vehicle hit (in :meth:`HighwaySim.kinematics` order), -1 without a
    collision, ``(B,) int64``."""
    final_obs: np.ndarray
    """Last observation of the episodes that ended this step (rows where an episode ended)."""
    final_states: np.ndarray
    """Physical state matching ``final_obs``."""


class SingleStep(NamedTuple):
    """One step of a single environment as Python scalars (see :meth:`HighwaySim.step_single`)."""

    obs: np.ndarray
    """Normalized observation ``(20,) float32`` (copy)."""
    state: np.ndarray
    """Physical state ``(20,) float64`` (copy)."""
    reward: float
    """Total reward."""
    reward_terms: tuple[float, float, float, float]
    """Speed, lane, gap and collision terms."""
    terminated: bool
    """A collision ended the episode."""
    truncated: bool
    """The time limit ended the episode."""
    collision: bool
    """The ego collided."""
    rule_violation: bool
    """The static rule fails after the step."""
    lane_change: bool
    """The ego's lane index changed."""
    cost: float
    """The step's cost."""
    collision_cause: int
    """Class of the collision (0 = none; see :data:`~safelane.rl.highway.responsibility.COLLISION_CAUSES`)."""
    ego_responsible: bool
    """The ego is responsible for the collision by RSS."""
    collision_vehicle: int
    """Index of the traffic vehicle the ego collided with (-1: none)."""


class Scene(NamedTuple):
    """A hand-built situation to load into one environment (tests, replays, what-if checks)."""

    ego_y_m: float
    """Ego lateral position [m]."""
    ego_v_mps: float
    """Ego speed [m/s]."""
    traffic: tuple[tuple[float, ...], ...] = ()
    """``(dx, y, v)`` per traffic vehicle, each keeping its lane with desired speed ``v``; or
    ``(dx, y, v, y_target)`` for one already changing lanes toward ``y_target``."""
    step: int = 0
    """Steps already taken in the episode."""


class TrafficKinematics(NamedTuple):
    """Raw vehicle kinematics for replay and visualization (copies; NaN beyond ``n_traffic``)."""

    ego_y_m: np.ndarray
    """Ego lateral position, ``(B,)``."""
    ego_v_mps: np.ndarray
    """Ego speed, ``(B,)``."""
    dx_m: np.ndarray
    """Traffic position relative to the ego (ring coordinates), ``(B, N)``."""
    y_m: np.ndarray
    """Traffic lateral position, ``(B, N)``."""
    v_mps: np.ndarray
    """Traffic speed, ``(B, N)``."""
    n_traffic: np.ndarray
    """Active traffic vehicles per environment, ``(B,)``."""


class HighwaySim:
    """A batch of highway environments.

    Args:
        num_envs: number of environments stepped together (>= 1).
        config: simulator configuration.
        autoreset: reset an environment in the same step its episode ends (its final observation is
            in :attr:`StepResult.final_obs`). Without it, stepping a finished environment is an error.
        parallel: use all threads; by default only for batches of :data:`PARALLEL_MIN_ENVS` or more.
    """

    handed_as_copy = True
    """A plug-in is handed a copy (:func:`safelane.core.plugins.handed`): it may step it freely."""

    def __init__(self, num_envs: int, config: HighwayConfig | None = None, *,
                 autoreset: bool = True, parallel: bool | None = None) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ConfigError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.config = config if config is not None else HighwayConfig()
        self.num_envs = int(num_envs)
        self.autoreset = autoreset
        use_parallel = self.num_envs >= PARALLEL_MIN_ENVS if parallel is None else parallel
        self._step_kernel = K.step_parallel if use_parallel else K.step_serial
        # the config values the kernels read, by name; they get them as a one-row structured array
        self.kernel_params = K.KernelParams.from_config(self.config)
        self._params = self.kernel_params.to_array()
        self._speeds = np.asarray(self.config.traffic.speed_choices_mps, dtype=np.float64)
        B, N = self.num_envs, max(1, self.config.traffic.count_max)
        cells = self.config.n_lanes * int(2 * self.config.wrap_m // self.config.traffic.spawn_cell_m)
        self._ego = np.zeros((B, 2))
        self._veh = np.full((B, N, K.N_VCOLS), np.nan)
        self._n_traffic = np.zeros(B, dtype=np.int64)
        self._t = np.zeros(B, dtype=np.int64)
        self._rng = np.zeros(B, dtype=np.uint64)
        self._cells = np.zeros((B, max(1, cells)), dtype=np.int64)
        self._state = np.zeros((B, STATE_DIM))
        self._obs = np.zeros((B, STATE_DIM), dtype=np.float32)
        self._final_state = np.zeros((B, STATE_DIM))
        self._final_obs = np.zeros((B, STATE_DIM), dtype=np.float32)
        self._affine = np.stack(observation_affine(self.config))
        self._scalars = np.zeros((B, K.N_SCALARS))
        self._flags = np.zeros((B, K.N_FLAGS), dtype=np.bool_)
        self._causes = np.zeros((B, 2), dtype=np.int64)  # (cause code, vehicle hit or -1)
        self._needs_reset = np.ones(B, dtype=np.bool_)
        self._one_action = np.zeros(1, dtype=np.int64)

    def reset(self, seeds: Sequence[int] | None = None,
              mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Start new episodes.

        Args:
            seeds: one seed per environment; ``None`` continues each environment's random stream
                (which must have been seeded before).
            mask: reset only these environments (boolean ``(B,)``); by default all.

        Returns:
            Copies of the normalized observations ``(B, 20) float32`` and physical states.
        """
        mask = np.ones(self.num_envs, dtype=np.bool_) if mask is None else np.asarray(mask, bool)
        if mask.shape != (self.num_envs,):
            raise EnvStateError(f"reset mask must have shape ({self.num_envs},), got {mask.shape}")
        if seeds is not None:
            seeds = list(seeds)
            if len(seeds) != self.num_envs:
                raise ConfigError(f"need {self.num_envs} seeds, got {len(seeds)}")
            for b in np.flatnonzero(mask):
                self._rng[b] = seed_state(int(seeds[b]))
        elif not np.any(self._rng[mask]) and np.any(mask):
            raise EnvStateError("the first reset needs seeds")
        K.reset_serial(mask, self._ego, self._veh, self._n_traffic, self._t, self._rng,
                       self._params, self._speeds, self._cells, self._affine, self._state,
                       self._obs)
        self._needs_reset[mask] = False
        return self._obs.copy(), self._state.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every environment by one decision step with ``actions`` (``(B,)`` in 0..7)."""
        self._advance(validate_actions(actions, self.num_envs))
        flags = self._flags
        return StepResult(
            obs=self._obs.copy(), states=self._state.copy(),
            rewards=self._scalars[:, K.O_REWARD].copy(),
            reward_terms=self._scalars[:, K.O_SPEED:K.O_COST].copy(),
            terminations=flags[:, K.F_TERMINATED].copy(),
            truncations=flags[:, K.F_TRUNCATED].copy(),
            collisions=flags[:, K.F_COLLISION].copy(),
            rule_violations=flags[:, K.F_VIOLATION].copy(),
            lane_changes=flags[:, K.F_LANE_CHANGE].copy(),
            costs=self._scalars[:, K.O_COST].copy(), collision_causes=self._causes[:, 0].copy(),
            ego_responsible=flags[:, K.F_RESPONSIBLE].copy(), collision_vehicles=self._causes[:, 1].copy(),
            final_obs=self._final_obs.copy(), final_states=self._final_state.copy(),
        )

    def step_single(self, action: int) -> SingleStep:
        """Fast path of :meth:`step` for a batch of one with a scalar action (Python scalars out)."""
        if self.num_envs != 1:
            raise EnvStateError("step_single() needs num_envs == 1")
        if not (type(action) is int or isinstance(action, np.integer)) or not 0 <= action < N_ACTIONS:
            action = validate_actions(action, 1)[0]
        self._one_action[0] = action
        self._advance(self._one_action)
        f, s = self._flags[0], self._scalars[0]
        return SingleStep(
            self._obs[0].copy(), self._state[0].copy(), float(s[K.O_REWARD]),
            (float(s[K.O_SPEED]), float(s[K.O_LANE]), float(s[K.O_GAP]), float(s[K.O_COLLISION])),
            bool(f[K.F_TERMINATED]), bool(f[K.F_TRUNCATED]), bool(f[K.F_COLLISION]),
            bool(f[K.F_VIOLATION]), bool(f[K.F_LANE_CHANGE]), float(s[K.O_COST]),
            int(self._causes[0, 0]), bool(f[K.F_RESPONSIBLE]), int(self._causes[0, 1]),
        )

    def current(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the current normalized observations and physical states."""
        return self._obs.copy(), self._state.copy()

    STATE_ARRAYS = ("_ego", "_veh", "_n_traffic", "_t", "_rng", "_state", "_obs", "_needs_reset")
    """Arrays that determine the batch's future (checkpointed by :meth:`arrays`)."""

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the arrays that determine the future, for a checkpoint."""
        return {name.lstrip("_"): getattr(self, name).copy() for name in self.STATE_ARRAYS}

    def copy(self) -> HighwaySim:
        """An independent copy of the batch: stepping or writing into it leaves this one as it was.

        What a user's risk source is handed inside a rollout (the plug-in contract): every array the
        simulator holds is copied (its cost: benchmarks/bench_trust.py), the configs are immutable.
        """
        clone = copy.copy(self)
        for name, value in vars(self).items():
            if isinstance(value, np.ndarray):
                setattr(clone, name, value.copy())
        return clone

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`arrays` output (same num_envs and config)."""
        for name in self.STATE_ARRAYS:
            current, value = getattr(self, name), arrays[name.lstrip("_")]
            if current.shape != value.shape or current.dtype != value.dtype:
                raise ConfigError(f"simulator array {name.lstrip('_')!r} is {value.dtype}"
                                  f"{list(value.shape)}, expected {current.dtype}{list(current.shape)}")
            current[...] = value

    def _advance(self, actions: np.ndarray) -> None:
        if self._needs_reset.any():
            raise EnvStateError("step() called on an environment whose episode ended; call reset()")
        self._step_kernel(self._ego, self._veh, self._n_traffic, self._t, self._rng, actions,
                          self._params, self._speeds, self._cells, self._affine, self._state,
                          self._obs, self._final_state, self._final_obs, self._scalars, self._flags,
                          self._causes, self.autoreset)
        if not self.autoreset:
            self._needs_reset |= self._flags[:, K.F_TERMINATED] | self._flags[:, K.F_TRUNCATED]

    def load_scene(self, b: int, scene: Scene, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Replace environment ``b``'s situation with ``scene``; returns its (obs, state) copies."""
        if len(scene.traffic) > self._veh.shape[1]:
            raise ConfigError(f"scene has {len(scene.traffic)} vehicles; this sim holds "
                              f"{self._veh.shape[1]} (traffic count_max)")
        self._ego[b] = (scene.ego_y_m, scene.ego_v_mps)
        self._veh[b] = np.nan
        for i, vehicle in enumerate(scene.traffic):
            if len(vehicle) not in (3, 4):
                raise ConfigError(f"scene vehicle {i} needs (dx, y, v) or (dx, y, v, y_target), "
                                  f"got {vehicle!r}")
            dx, y, v = vehicle[:3]
            target = vehicle[3] if len(vehicle) == 4 else y
            self._veh[b, i, [K.V_DX, K.V_Y, K.V_V, K.V_VMAX, K.V_YTGT, K.V_BRAKE, K.V_AGG,
                             K.V_ACC, K.V_NTGT]] = (dx, y, v, v, target, 0.0, 0.0, 0.0, target)
        self._n_traffic[b] = len(scene.traffic)
        self._t[b] = scene.step
        self._rng[b] = seed_state(seed)
        self._needs_reset[b] = False
        K.start_tracking(b, self._ego, self._veh, self._n_traffic, self._params)
        K.observe(b, self._ego, self._veh, self._n_traffic, self._params, self._state)
        self._obs[b] = normalize_states(self._state[b], self.config)
        return self._obs[b].copy(), self._state[b].copy()

    @property
    def n_traffic(self) -> np.ndarray:
        """Traffic vehicles in each environment's current episode (copy)."""
        return self._n_traffic.copy()

    def kinematics(self) -> TrafficKinematics:
        """Raw positions and speeds of the ego and traffic right now (copies)."""
        return TrafficKinematics(
            ego_y_m=self._ego[:, 0].copy(), ego_v_mps=self._ego[:, 1].copy(),
            dx_m=self._veh[:, :, K.V_DX].copy(), y_m=self._veh[:, :, K.V_Y].copy(),
            v_mps=self._veh[:, :, K.V_V].copy(), n_traffic=self._n_traffic.copy(),
        )

    @property
    def steps_in_episode(self) -> np.ndarray:
        """Steps taken in each environment's current episode (copy)."""
        return self._t.copy()


def validate_actions(actions, num_envs: int) -> np.ndarray:
    """Return ``actions`` as a contiguous ``(num_envs,) int64`` array, or raise :class:`ActionError`.

    Floats are accepted only when finite and integral; booleans, other shapes and values outside
    0..7 are refused.
    """
    arr = np.asarray(actions)
    if arr.ndim == 0 and num_envs == 1:
        arr = arr.reshape(1)
    if arr.shape != (num_envs,):
        raise ActionError(f"actions must have shape ({num_envs},), got {arr.shape}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            raise ActionError("actions contain NaN or inf")
        if not np.all(arr == np.round(arr)):
            raise ActionError("actions must be integers in 0..7")
    elif arr.dtype.kind not in "iu":
        raise ActionError(f"actions must be integers in 0..7, got dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= N_ACTIONS):
        raise ActionError(f"actions must be in 0..{N_ACTIONS - 1}, got {arr.min()}..{arr.max()}")
    return np.ascontiguousarray(arr, dtype=np.int64)
