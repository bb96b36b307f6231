"""Record whole episodes of a policy on the batched simulator (the input of rollout datasets).

The loop is :class:`~safelane.rl.agent.quota.QuotaRollout`, the one evaluation runs too: each environment
runs a fixed quota of episodes, so which episodes are kept does not depend on which end first; episodes
come back ordered by (environment, episode within it), so the same policy and seed give the same data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from safelane.core.definitions import N_ACTIONS, STATE_DIM
from safelane.core.episode import EpisodeData
from safelane.rl.agent.oracle import Oracle, candidate_risks
from safelane.rl.agent.quota import QuotaRollout
from safelane.rl.agent.safety import SafetyModule, allowed_actions
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.policies import Policy
from safelane.rl.highway.sim import HighwaySim

_STEP_FIELDS = ("state", "next_state", "policy_action", "action", "reward", "terminated", "truncated",
                "collision", "override", "rule_violation", "ego_y", "ego_v", "traffic_dx",
                "traffic_y", "traffic_v", "cost", "collision_cause", "ego_responsible",
                "collision_vehicle")


@dataclass(frozen=True)
class CounterfactualLabeller:
    """What labels every candidate action of a recorded step (``collect --counterfactual oracle:N``).

    Args:
        oracle: the simulator oracle whose copies roll the greedy behaviour policy behind ``shield``
            after the candidate (as the ``oracle:N`` risk source does), with common random numbers.
        shield: the handcrafted shield: which candidates it lets through is recorded too.
        every: label steps 0, every, 2 * every, ... of each episode (others hold NaN).
    """

    oracle: Oracle
    shield: SafetyModule
    every: int = 1

    def allowed(self, states: np.ndarray) -> np.ndarray:
        """``(E, 8)``: the candidates the shield lets through in ``states``."""
        return allowed_actions(self.shield, states)

    def risks(self, sim: HighwaySim, envs: np.ndarray, keys: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """``(E, 8)``: every candidate's ``P(violation or collision within k)`` from the oracle."""
        candidates = np.broadcast_to(np.arange(N_ACTIONS, dtype=np.int64), (len(envs), N_ACTIONS))
        return candidate_risks(self.oracle, sim, envs, keys, steps, candidates)


def record_episodes(policy: Policy, episodes: int, config: HighwayConfig, num_envs: int, seed: int,
                    shield: SafetyModule | None = None, epsilon: float = 0.0,
                    on_episode: Callable[[EpisodeData], None] | None = None,
                    oracle: Oracle | None = None, counterfactual: CounterfactualLabeller | None = None,
                    propensity: bool = False) -> list[EpisodeData]:
    """Roll ``policy`` out for exactly ``episodes`` episodes and return them, ordered.

    Args:
        policy: the behaviour policy.
        episodes: episodes to record (> 0).
        config: the highway.
        num_envs: environments per batch (environment b is seeded ``seed + b``).
        seed: base seed; also seeds the epsilon exploration.
        shield: a runtime shield whose pre-action check replaces unsafe actions (recorded as
            ``override``; ``policy_action`` keeps the policy's choice).
        epsilon: probability of a uniformly random policy action at each step.
        on_episode: called with each episode as it completes (progress bars).
        oracle: if given, each recorded step also gets the oracle's estimates from the full simulator
            state with the executed action first (the episode's ``oracle_*`` fields). The oracle
            copies the environments and leaves them as they were, so the recorded transitions are
            those of the same call without it.
        counterfactual: if given, each step also records which candidates the handcrafted shield
            allows and, every ``counterfactual.every`` steps, every candidate's oracle risk (the
            episode's ``cf_*`` fields; the transitions are those of the same call without it).
        propensity: also record the behaviour's probability of each ``policy_action``.
    """
    roll = QuotaRollout(policy, episodes, config, num_envs, seed, shield, epsilon,
                        np.random.default_rng([seed, 0xC011EC7]))
    sim, num_envs = roll.sim, roll.num_envs
    buf = _Buffers(num_envs, config.episode_steps, max(1, config.traffic.count_max),
                   None if oracle is None else oracle.horizon, counterfactual is not None, propensity)
    t = np.zeros(num_envs, dtype=np.int64)
    recorded = np.zeros(num_envs, dtype=np.int64)  # episodes finished per environment (oracle keys)
    rows = np.arange(num_envs)
    done: list[list[EpisodeData]] = [[] for _ in range(num_envs)]
    while roll.running:
        kin, states = sim.kinematics(), roll.states
        act = roll.decide()
        if oracle is not None:
            _estimate(oracle, sim, buf, roll.quota, t, act.executed,
                      (seed + rows) * ORACLE_KEY_STRIDE + recorded)
        if counterfactual is not None:
            keys = (seed + rows) * ORACLE_KEY_STRIDE + recorded
            _label(counterfactual, sim, buf, roll.quota, t, states, keys)
        if propensity:
            buf.write(rows, t, policy_prob=act.propensity)
        out = roll.step(act)
        r = out.result
        next_states = np.where(out.ended[:, None], r.final_states, r.states)
        buf.write(rows, t, state=states, next_state=next_states, policy_action=act.chosen,
                  action=act.executed, reward=r.rewards, terminated=r.terminations, truncated=r.truncations,
                  collision=r.collisions, override=act.override, rule_violation=r.rule_violations,
                  ego_y=kin.ego_y_m, ego_v=kin.ego_v_mps, traffic_dx=kin.dx_m, traffic_y=kin.y_m,
                  traffic_v=kin.v_mps, cost=r.costs, collision_cause=r.collision_causes,
                  ego_responsible=r.ego_responsible, collision_vehicle=r.collision_vehicles)
        t += 1
        for b in out.counted:
            episode = buf.episode(b, int(t[b]), seed + b, int(out.n_traffic[b]))
            done[b].append(episode)
            recorded[b] += 1
            if on_episode is not None:
                on_episode(episode)
        t[out.ended] = 0
    return [e for env_episodes in done for e in env_episodes]


ORACLE_KEY_STRIDE = 1 << 20
"""Oracle key of an episode: its environment's seed times this, plus the episodes that environment
recorded before it."""


def _estimate(oracle: Oracle, sim: HighwaySim, buf: _Buffers, quota: np.ndarray, t: np.ndarray,
              executed: np.ndarray, keys: np.ndarray) -> None:
    """The oracle's estimates for the environments still recording, written at their step."""
    active = np.flatnonzero(quota > 0)
    est = oracle.estimate(sim, active, keys[active], t[active], first_actions=executed[active])
    buf.write(active, t[active], oracle_p_step=est.p_at_step, oracle_p_within=est.p_within,
              oracle_mean_future=est.mean_future)


def _label(labeller: CounterfactualLabeller, sim: HighwaySim, buf: _Buffers, quota: np.ndarray, t: np.ndarray,
           states: np.ndarray, keys: np.ndarray) -> None:
    """The allowed candidates of the environments still recording, and their risks on labelled steps."""
    active = np.flatnonzero(quota > 0)
    buf.write(active, t[active], cf_allowed=labeller.allowed(np.asarray(states)[active]))
    labelled = active[t[active] % labeller.every == 0]
    risk = np.full((len(active), N_ACTIONS), np.nan)
    if len(labelled):
        risk[np.isin(active, labelled)] = labeller.risks(sim, labelled, keys[labelled], t[labelled])
    buf.write(active, t[active], cf_risk=risk)


class _Buffers:
    """Per-environment arrays of the episode in progress, written for all environments at once."""

    def __init__(self, n_envs: int, max_steps: int, max_traffic: int, oracle_horizon: int | None = None,
                 counterfactual: bool = False, propensity: bool = False) -> None:
        shapes = {"state": (STATE_DIM,), "next_state": (STATE_DIM,), "traffic_dx": (max_traffic,),
                  "traffic_y": (max_traffic,), "traffic_v": (max_traffic,)}
        dtypes = {"policy_action": np.int64, "action": np.int64, "terminated": bool, "truncated": bool,
                  "collision": bool, "override": bool, "rule_violation": bool, "collision_cause": np.int64,
                  "ego_responsible": bool, "collision_vehicle": np.int64}
        fields = _STEP_FIELDS
        if oracle_horizon is not None:
            k = oracle_horizon
            shapes |= {"oracle_p_step": (k,), "oracle_mean_future": (k, STATE_DIM)}
            fields += ("oracle_p_step", "oracle_p_within", "oracle_mean_future")
        if counterfactual:
            shapes |= {"cf_risk": (N_ACTIONS,), "cf_allowed": (N_ACTIONS,)}
            dtypes |= {"cf_allowed": bool}
            fields += ("cf_risk", "cf_allowed")
        if propensity:
            fields += ("policy_prob",)
        self.arrays = {name: np.zeros((n_envs, max_steps, *shapes.get(name, ())),
                                      dtype=dtypes.get(name, np.float64)) for name in fields}

    def write(self, rows: np.ndarray, t: np.ndarray, **values: np.ndarray) -> None:
        """Store one step of every environment at its own step index ``t[b]``."""
        for name, value in values.items():
            self.arrays[name][rows, t] = value

    def episode(self, b: int, length: int, seed: int, n_traffic: int) -> EpisodeData:
        """Copy environment ``b``'s finished episode out of the buffers."""
        out = {name: arr[b, :length].copy() for name, arr in self.arrays.items()}
        for name in ("traffic_dx", "traffic_y", "traffic_v"):
            out[name] = out[name][:, :n_traffic]
        return EpisodeData(env=b, seed=seed, n_traffic=n_traffic, **out)
