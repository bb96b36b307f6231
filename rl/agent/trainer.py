"""Algorithm 1 of the seed paper for a batch of independent DDQN agents, one environment each.

Each lockstep step: every agent acts epsilon-greedily; each safety module may replace an unsafe
action (storing the unsafe pair as a terminal ``-R`` sample); the batched simulator steps; each
module judges the transition (a violation's reward becomes at most ``-R`` and the transition goes to
the collision buffer); the rest goes to the safe buffer; every agent takes one gradient step on a
mini-batch drawn 50 % / 50 % from its two buffers. The ``none`` variant has no modules and one
uniform buffer; so has ``lagrangian``, which learns from ``r - lambda * cost`` with a PID-controlled
multiplier per agent (:mod:`safelane.rl.agent.lagrangian`) instead of a shield. Agents finish
independently after ``episodes`` episodes each.
"""

from __future__ import annotations

import numpy as np

from safelane.core.checks import check_range
from safelane.core.errors import ConfigError
from safelane.rl.agent.config import (
    SHIELDED_VARIANTS,
    AgentSpec,
    DDQNConfig,
    EpisodeLog,
    EvalLog,
    LagrangianConfig,
    SafetyConfig,
)
from safelane.rl.agent.ddqn import AgentBatch, epsilon_at
from safelane.rl.agent.evaluation import overall, run_episodes
from safelane.rl.agent.lagrangian import PIDLagrangian
from safelane.rl.agent.policy import GreedyQPolicy
from safelane.rl.agent.replay import RingBuffer
from safelane.rl.agent.safety import HandcraftedSafety, SafetyModule
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.sim import HighwaySim

_NEVER = np.iinfo(np.int64).max


class DDQNTrainer:
    """Trains ``len(specs)`` agents in lockstep on one batched simulator.

    Args:
        specs: the agents (seed and variant each).
        highway: the simulator configuration.
        ddqn: learner hyperparameters.
        safety: module penalties.
        episodes: training episodes per agent.
        eval_every: greedy evaluation every this many episodes (and at 0 and at the end).
        eval_episodes: episodes per evaluation, on seeds ``eval_seed + i``.
        eval_seed: first evaluation seed (fixed, so every evaluation sees the same traffic).
        extra_modules: further safety modules per variant name (the learned module of ``both``).
        lagrangian: the constraint and gains of the ``lagrangian`` agents' multiplier.
    """

    def __init__(self, specs: list[AgentSpec], highway: HighwayConfig, ddqn: DDQNConfig,
                 safety: SafetyConfig, episodes: int, eval_every: int = 100, eval_episodes: int = 20,
                 eval_seed: int = 1_000_000,
                 extra_modules: dict[str, list[SafetyModule]] | None = None,
                 lagrangian: LagrangianConfig | None = None) -> None:
        check_range("episodes", episodes, at_least=1)
        if not specs:
            raise ConfigError("need at least one agent")
        self.specs, self.highway, self.ddqn, self.episodes = specs, highway, ddqn, episodes
        self.eval_every, self.eval_episodes, self.eval_seed = eval_every, eval_episodes, eval_seed
        n = len(specs)
        variants = np.array([s.variant for s in specs])
        self.dual = np.isin(variants, SHIELDED_VARIANTS)
        self.lagrange = PIDLagrangian(n, lagrangian or LagrangianConfig(), variants == "lagrangian")
        handcrafted = HandcraftedSafety(highway, safety.handcraft_penalty)
        self.modules: list[tuple[SafetyModule, np.ndarray]] = [(handcrafted, self.dual.copy())]
        for variant, modules in (extra_modules or {}).items():
            self.modules += [(m, variants == variant) for m in modules]
        if "both" in variants and not extra_modules:
            raise ConfigError("the 'both' variant needs the learned safety module (a predictor)")
        self.agents = AgentBatch([s.seed for s in specs], ddqn)
        self.main = RingBuffer(n, ddqn.buffer_size)
        self.collision = RingBuffer(n, ddqn.collision_buffer_size)
        self.sim = HighwaySim(n, highway)
        self.obs, self.states = self.sim.reset(seeds=[s.seed for s in specs])
        for m, _ in self.modules:  # modules that look at the simulator (the oracle signal)
            if hasattr(m, "attach"):
                m.attach(self.sim, np.array([s.seed for s in specs], dtype=np.int64), self.agents)
        self.counters = {name: np.zeros(n, dtype=np.int64) for name in
                         ("episodes_done", "env_steps", "length", "next_eval", "loss_count")}
        self.sums = {"reward": np.zeros(n), "loss": np.zeros(n), "cost": np.zeros(n)}
        self.module_counts = {f"{kind}_{m.name}": np.zeros(n, dtype=np.int64)
                              for m, _ in self.modules for kind in ("overrides", "violations")}
        self._all_true = np.ones(n, dtype=bool)

    @property
    def active(self) -> np.ndarray:
        """Agents that still have episodes to run."""
        return self.counters["episodes_done"] < self.episodes

    @property
    def done(self) -> bool:
        """Every agent has finished."""
        return not self.active.any()

    def step(self) -> tuple[list[EpisodeLog], list[EvalLog]]:
        """One lockstep step of every agent; returns the episodes and evaluations it finished."""
        evals = self._due_evaluations()
        active = self.active
        c = self.counters
        eps = epsilon_at(c["env_steps"], self.ddqn)
        policy_actions = self.agents.act(self.obs, eps, active)
        actions = self._shield(policy_actions, active)
        r = self.sim.step(actions)
        ended = r.terminations | r.truncations
        if ended.any():  # the stored next state of an ended episode is its last, not the reset's
            next_obs = np.where(ended[:, None], r.final_obs, r.obs)
            next_states = np.where(ended[:, None], r.final_states, r.states)
        else:
            next_obs, next_states = r.obs, r.states
        self._store(actions, r, next_obs, next_states, active)
        c["env_steps"] += active
        learners = active & (c["env_steps"] > self.ddqn.learning_starts)
        if self.ddqn.train_every > 1:
            learners &= c["env_steps"] % self.ddqn.train_every == 0
        if learners.any():
            losses = self.agents.learn(learners, self.main, self.collision, self.dual,
                                       self.lagrange.multiplier)
            self.sums["loss"] += np.where(learners, losses, 0.0)
            c["loss_count"] += learners
        self.sums["reward"] += np.where(active, r.rewards, 0.0)
        self.sums["cost"] += np.where(active, r.costs, 0.0)
        c["length"] += active
        episodes = self._finish_episodes(ended & active, r, eps)
        for m, _ in self.modules:
            m.episode_start(ended)
        self.obs, self.states = r.obs, r.states
        if episodes:  # an agent that just finished its budget is evaluated once more
            evals += self._due_evaluations(final_only=True)
        return episodes, evals

    # --- the pieces of a step ------------------------------------------------------------------
    def _shield(self, actions: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Apply every module's pre-action check; unsafe pairs become terminal -R samples."""
        executed = actions.copy()
        for module, mask in self.modules:
            verdict = module.pre_action(self.states, executed)
            if verdict is None:
                continue
            unsafe = verdict.unsafe & mask & active
            if unsafe.any():
                penalty = np.full(len(actions), -module.penalty, dtype=np.float32)
                self.collision.add(unsafe, self.obs, executed, penalty, self.obs, self._all_true)
                executed = np.where(unsafe, verdict.replacement, executed)
                self.module_counts[f"overrides_{module.name}"] += unsafe
        return executed

    def _store(self, actions, r, next_obs, next_states, active) -> None:
        """Route the transitions to the safe and collision buffers (the paper's Algorithm 1, lines 9-17)."""
        rewards = r.rewards.astype(np.float32)
        to_collision = np.zeros(len(actions), dtype=bool)
        collision_reward = rewards.copy()
        for module, mask in self.modules:
            verdict = module.post_action(self.states, actions, next_states, r.collisions)
            if verdict is None:
                continue
            violation = verdict.violation & mask & active
            self.module_counts[f"violations_{module.name}"] += violation
            r_module = module.penalty if verdict.penalty is None else verdict.penalty
            penalized = np.minimum(rewards, -r_module).astype(np.float32)
            if verdict.exclusive:
                to_collision |= violation
                collision_reward = np.where(violation, np.minimum(collision_reward, penalized),
                                            collision_reward)
            elif violation.any():
                stored_next = next_obs if verdict.next_obs is None else verdict.next_obs
                self.collision.add(violation, self.obs, actions, penalized, stored_next,
                                   self._all_true)
        self.main.add(active & ~to_collision, self.obs, actions, rewards, next_obs, r.terminations,
                      r.costs)
        collided = active & to_collision
        if collided.any():
            self.collision.add(collided, self.obs, actions, collision_reward, next_obs, self._all_true,
                               r.costs)

    def _finish_episodes(self, finished: np.ndarray, r, eps: np.ndarray) -> list[EpisodeLog]:
        c, logs = self.counters, []
        self.lagrange.update(finished, self.sums["cost"])
        for a in np.flatnonzero(finished):
            c["episodes_done"][a] += 1
            spec = self.specs[a]
            logs.append(EpisodeLog(
                agent=int(a), seed=spec.seed, variant=spec.variant, episode=int(c["episodes_done"][a]),
                env_steps=int(c["env_steps"][a]), total_reward=float(self.sums["reward"][a]),
                length=int(c["length"][a]), collision=bool(r.terminations[a]),
                cost=float(self.sums["cost"][a]), lagrange_multiplier=float(self.lagrange.multiplier[a]),
                overrides={k.removeprefix("overrides_"): int(v[a]) for k, v in self.module_counts.items()
                           if k.startswith("overrides_")},
                violations={k.removeprefix("violations_"): int(v[a]) for k, v in self.module_counts.items()
                            if k.startswith("violations_")},
                epsilon=float(eps[a]),
                mean_loss=float(self.sums["loss"][a] / c["loss_count"][a]) if c["loss_count"][a]
                else float("nan"),
            ))
            for arr in (c["length"], c["loss_count"], *self.module_counts.values()):
                arr[a] = 0
            for arr in self.sums.values():
                arr[a] = 0.0
        return logs

    def _due_evaluations(self, final_only: bool = False) -> list[EvalLog]:
        c, logs = self.counters, []
        done = c["episodes_done"]
        if final_only:  # the last evaluation of an agent that just finished its budget
            due = (done >= self.episodes) & (c["next_eval"] != _NEVER)
        else:
            due = done >= c["next_eval"]
        if not due.any():
            return logs
        for a in np.flatnonzero(due):
            logs.append(self.evaluate(int(a)))
            c["next_eval"][a] = (done[a] // self.eval_every + 1) * self.eval_every
            if done[a] >= self.episodes:
                c["next_eval"][a] = _NEVER
        return logs

    def evaluate(self, agent: int) -> EvalLog:
        """Greedy evaluation of one agent (its runtime shield active for safe variants)."""
        spec = self.specs[agent]
        shield = self.modules[0][0] if self.dual[agent] else None
        result = run_episodes(GreedyQPolicy(self.agents.theta[agent]), self.eval_episodes,
                              self.highway, num_envs=self.eval_episodes, seed=self.eval_seed,
                              shield=shield)
        stats = overall(result.episodes)
        return EvalLog(agent, spec.seed, spec.variant, int(self.counters["episodes_done"][agent]),
                       stats.mean_return, stats.collision_rate, stats.mean_speed_mps,
                       stats.overrides_per_episode)

    # --- checkpoints -------------------------------------------------------------------------
    def arrays(self, copy: bool = True) -> dict[str, np.ndarray]:
        """Every array the future of the run depends on (for a checkpoint).

        With ``copy=False`` the agents' and buffers' arrays are views, for a caller that writes them out
        before the next step (the checkpoint: a copy of the replay buffers was 25 % of its time).
        """
        keep = (lambda v: v.copy()) if copy else (lambda v: v)  # noqa: E731
        out = {f"agents.{k}": keep(v) for k, v in self.agents.arrays().items()}
        out |= {f"main.{k}": keep(v) for k, v in self.main.arrays().items()}
        out |= {f"collision.{k}": keep(v) for k, v in self.collision.arrays().items()}
        out |= {f"sim.{k}": v for k, v in self.sim.arrays().items()}
        out |= {f"counters.{k}": v.copy() for k, v in self.counters.items()}
        out |= {f"sums.{k}": v.copy() for k, v in self.sums.items()}
        out |= {f"modules.{k}": v.copy() for k, v in self.module_counts.items()}
        out |= {f"lagrange.{k}": v.copy() for k, v in self.lagrange.arrays().items()}
        for module, _ in self.modules:  # modules with history (the learned one) save it too
            out |= {f"module_state.{module.name}.{k}": v for k, v in module.arrays().items()}
        out |= {"obs": self.obs.copy(), "states": self.states.copy()}
        return out

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`arrays` output; raises ConfigError on a missing or misshapen array."""
        expected = self.arrays(copy=False)
        missing = sorted(set(expected) - set(arrays))
        if missing:
            raise ConfigError(f"checkpoint lacks {', '.join(missing[:3])}")
        for key, ref in expected.items():
            if arrays[key].shape != ref.shape or arrays[key].dtype != ref.dtype:
                raise ConfigError(f"checkpoint array {key!r} is {arrays[key].dtype}"
                                  f"{list(arrays[key].shape)}, expected {ref.dtype}{list(ref.shape)}")
        group = lambda prefix: {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}  # noqa: E731
        self.agents.load(group("agents."))
        self.main.load(group("main."))
        self.collision.load(group("collision."))
        self.sim.load(group("sim."))
        for k, v in group("counters.").items():
            self.counters[k][...] = v
        for k, v in group("sums.").items():
            self.sums[k][...] = v
        for k, v in group("modules.").items():
            self.module_counts[k][...] = v
        self.lagrange.load(group("lagrange."))
        for module, _ in self.modules:
            module.load(group(f"module_state.{module.name}."))
        self.obs, self.states = arrays["obs"].copy(), arrays["states"].copy()
