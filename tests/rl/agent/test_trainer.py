"""Algorithm 1 for a batch of agents: buffer routing, shielding, and batch/separate equivalence."""

import numpy as np
import pytest

from safelane.core.errors import ConfigError
from safelane.rl.agent.config import AgentSpec, DDQNConfig, SafetyConfig
from safelane.rl.agent.trainer import DDQNTrainer
from safelane.rl.highway.config import HighwayConfig

DDQN = DDQNConfig(learning_starts=50, buffer_size=2000, collision_buffer_size=500,
                  target_sync_every=20, epsilon_decay_steps=500)


def trainer(specs, episodes=3, **kw):
    return DDQNTrainer(specs, HighwayConfig(), DDQN, SafetyConfig(handcraft_penalty=10.0), episodes,
                       eval_every=1000, eval_episodes=2, **kw)


def run(tr, steps):
    logs = []
    for _ in range(steps):
        logs += tr.step()[0]
    return logs


def test_batched_agents_equal_separate_runs():
    specs = [AgentSpec(3, "handcrafted"), AgentSpec(4, "none")]
    batched = trainer(specs, episodes=50)
    run(batched, 400)
    for a, spec in enumerate(specs):
        alone = trainer([spec], episodes=50)
        run(alone, 400)
        np.testing.assert_allclose(batched.agents.theta[a], alone.agents.theta[0], rtol=1e-5, atol=1e-6)
        assert batched.counters["env_steps"][a] == alone.counters["env_steps"][0]
        np.testing.assert_array_equal(batched.main.actions[a], alone.main.actions[0])


def test_handcrafted_routing():
    tr = trainer([AgentSpec(0, "handcrafted")], episodes=5)
    logs = run(tr, 600)
    coll, main = tr.collision, tr.main
    n = coll.size[0]
    assert n > 0
    assert coll.terminal[0, :n].all()                      # every collision sample is terminal
    assert (coll.rewards[0, :n] <= -10.0).all()            # -R_handcraft (or the collision's -100)
    overrides = sum(e.overrides["handcrafted"] for e in logs) + tr.module_counts["overrides_handcrafted"][0]
    assert overrides > 0
    m = main.size[0]
    assert not main.terminal[0, :m].any()                  # crashes never reach the safe buffer
    assert m + n > 0


def test_none_variant_uses_one_buffer_and_keeps_truncation_non_terminal():
    tr = trainer([AgentSpec(1, "none")], episodes=20)
    logs = run(tr, 600)
    assert tr.collision.size[0] == 0
    crashes = sum(e.collision for e in logs)
    m = tr.main.size[0]
    assert m == 600 and tr.main.terminal[0, :m].sum() == crashes   # only crashes are terminal
    assert all(e.overrides["handcrafted"] == 0 for e in logs)


def test_agents_stop_after_their_episodes():
    tr = trainer([AgentSpec(0, "none"), AgentSpec(1, "none")], episodes=2)
    while not tr.done:
        tr.step()
    assert tr.counters["episodes_done"].tolist() == [2, 2]


def test_evaluations_at_zero_every_and_end():
    tr = DDQNTrainer([AgentSpec(0, "handcrafted")], HighwayConfig(), DDQN, SafetyConfig(), 5,
                     eval_every=2, eval_episodes=2)
    evals = []
    while not tr.done:
        evals += tr.step()[1]
    assert [e.episode for e in evals] == [0, 2, 4, 5]


def test_both_needs_a_learned_module():
    with pytest.raises(ConfigError, match="learned"):
        trainer([AgentSpec(0, "both")])
    with pytest.raises(ConfigError, match="unknown safety variant"):
        AgentSpec(0, "bogus")
