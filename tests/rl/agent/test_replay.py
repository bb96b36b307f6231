"""Replay buffers: ring overwrite, 50/50 sampling and terminal handling."""

import numpy as np

from safelane.rl.agent.config import DDQNConfig
from safelane.rl.agent.ddqn import AgentBatch
from safelane.rl.agent.replay import RingBuffer, sample_into
from safelane.rl.highway.rng import seed_state


def fill(buf, n, reward, terminal, agents=1):
    mask = np.ones(agents, dtype=bool)
    for i in range(n):
        obs = np.full((agents, 20), i, dtype=np.float32)
        buf.add(mask, obs, np.full(agents, i % 8), np.full(agents, reward, dtype=np.float32), obs,
                np.full(agents, terminal))


def draw(main, coll, dual, n=10_000):
    out = (np.empty((n, 20), np.float32), np.empty(n, np.int64), np.empty(n, np.float32),
           np.empty((n, 20), np.float32), np.empty(n, bool))
    rng = np.array([seed_state(0)])
    sample_into(0, main.as_tuple(), main.size[0], coll.as_tuple(), coll.size[0], dual, 0.0, rng, out)
    return out


def test_ring_buffer_overwrites_oldest():
    buf = RingBuffer(1, 5)
    fill(buf, 7, 1.0, False)
    assert buf.size[0] == 5 and buf.pos[0] == 2
    assert sorted(buf.obs[0, :, 0].tolist()) == [2, 3, 4, 5, 6]


def test_half_of_each_batch_comes_from_the_collision_buffer():
    main, coll = RingBuffer(1, 100), RingBuffer(1, 100)
    fill(main, 50, 1.0, False)
    fill(coll, 10, -10.0, True)
    _, _, rewards, _, terminal = draw(main, coll, dual=True)
    assert np.mean(rewards == -10.0) == 0.5
    assert terminal[rewards == -10.0].all() and not terminal[rewards == 1.0].any()


def test_single_buffer_variant_and_empty_collision_buffer_sample_main_only():
    main, coll = RingBuffer(1, 100), RingBuffer(1, 100)
    fill(main, 50, 1.0, False)
    assert (draw(main, coll, dual=True)[2] == 1.0).all()      # collision buffer still empty
    fill(coll, 10, -10.0, True)
    assert (draw(main, coll, dual=False)[2] == 1.0).all()     # the `none` variant


def test_samples_cover_the_buffer_uniformly():
    main, coll = RingBuffer(1, 100), RingBuffer(1, 100)
    fill(main, 40, 1.0, False)
    obs = draw(main, coll, dual=False, n=40_000)[0][:, 0]
    counts = np.bincount(obs.astype(int), minlength=40)
    assert counts.min() > 800 and counts.max() < 1200


def test_agent_batch_learns_from_its_buffers():
    agents = AgentBatch([0], DDQNConfig(batch_size=8, target_sync_every=2))
    main, coll = RingBuffer(1, 100), RingBuffer(1, 100)
    fill(main, 20, 1.0, False)
    fill(coll, 20, -10.0, True)
    before = agents.theta.copy()
    losses = agents.learn(np.ones(1, bool), main, coll, np.ones(1, bool))
    assert np.isfinite(losses[0]) and not np.array_equal(before, agents.theta)
    assert not np.array_equal(agents.target, agents.theta)
    agents.learn(np.ones(1, bool), main, coll, np.ones(1, bool))
    np.testing.assert_array_equal(agents.target, agents.theta)   # synced after 2 updates
