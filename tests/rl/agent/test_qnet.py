"""The compiled Q-network: forward, the double-DQN target and one Adam step against torch."""

import numpy as np
import pytest
import torch

from safelane.rl.agent import qnet


def test_double_dqn_targets_worked_by_hand():
    rewards = np.array([1.0, -10.0, 0.5])
    online = np.array([[0.0, 2.0, 1.0], [5.0, 1.0, 0.0], [3.0, 3.5, -1.0]])
    target = np.array([[7.0, 3.0, 9.0], [4.0, 4.0, 4.0], [1.0, -2.0, 8.0]])
    terminal = np.array([False, True, False])
    y = qnet.double_dqn_targets(rewards, online, target, terminal, 0.9, np.empty(3))
    # row 0: argmax online = 1 -> target 3.0 -> 1 + 0.9*3 = 3.7 (not max target 9)
    # row 1: terminal -> y = r; row 2: argmax online = 1 -> -2 -> 0.5 - 1.8 = -1.3
    np.testing.assert_allclose(y, [3.7, -10.0, -1.3])


def torch_net(row):
    layers = []
    for (w, b), last in zip(qnet.layer_views(row), (False, False, True), strict=True):
        lin = torch.nn.Linear(*w.shape)
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(w.T.copy()))
            lin.bias.copy_(torch.from_numpy(b.copy()))
        layers.append(lin)
        if not last:
            layers.append(torch.nn.LeakyReLU(qnet.LEAKY_SLOPE))
    return torch.nn.Sequential(*layers)


def batch(rng, n=32):
    return (rng.standard_normal((n, 20)).astype(np.float32), rng.integers(0, 8, n),
            (rng.standard_normal(n) * 5).astype(np.float32), rng.standard_normal((n, 20)).astype(np.float32),
            rng.random(n) < 0.3)


def test_forward_matches_torch():
    theta = qnet.init_params([3])
    x = np.random.default_rng(0).standard_normal((5, 20)).astype(np.float32)
    ours = qnet.q_values(theta, x[None])[0]
    ref = torch_net(theta[0])(torch.from_numpy(x)).detach().numpy()
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("huber", [False, True])
def test_update_matches_torch_autograd_and_adam(huber):
    rng = np.random.default_rng(1)
    theta = qnet.init_params([0])
    target = qnet.init_params([1])
    net, tgt = torch_net(theta[0]), torch_net(target[0])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    m, v = np.zeros_like(theta), np.zeros_like(theta)
    steps = np.zeros(1, dtype=np.int64)
    for _ in range(3):
        obs, act, rew, nxt, term = batch(rng)
        losses = np.zeros(1)
        qnet.ddqn_update(theta, target, m, v, steps, np.ones(1, bool), obs[None], act[None],
                         rew[None], nxt[None], term[None], 0.9, 1e-3, huber, losses)
        with torch.no_grad():
            a_star = net(torch.from_numpy(nxt)).argmax(1)
            y = torch.from_numpy(rew) + 0.9 * (~torch.from_numpy(term)) * \
                tgt(torch.from_numpy(nxt)).gather(1, a_star[:, None])[:, 0]
        q = net(torch.from_numpy(obs)).gather(1, torch.from_numpy(act)[:, None])[:, 0]
        loss = torch.nn.functional.smooth_l1_loss(q, y) if huber else torch.nn.functional.mse_loss(q, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert losses[0] == pytest.approx(loss.item(), rel=1e-4)
    ref = np.concatenate([np.r_[lin.weight.detach().numpy().T.ravel(), lin.bias.detach().numpy()]
                          for lin in net if isinstance(lin, torch.nn.Linear)])
    np.testing.assert_allclose(theta[0], ref, rtol=1e-4, atol=1e-6)


def test_loss_decreases_on_a_fixed_batch():
    rng = np.random.default_rng(2)
    theta, target = qnet.init_params([0]), qnet.init_params([0])
    m, v, steps = np.zeros_like(theta), np.zeros_like(theta), np.zeros(1, dtype=np.int64)
    obs, act, rew, nxt, term = batch(rng)
    losses, history = np.zeros(1), []
    for _ in range(200):
        qnet.ddqn_update(theta, target, m, v, steps, np.ones(1, bool), obs[None], act[None],
                         rew[None], nxt[None], term[None], 0.9, 1e-3, False, losses)
        history.append(losses[0])
    assert history[-1] < 0.1 * history[0]
    assert steps[0] == 200


def test_inactive_agents_are_untouched():
    rng = np.random.default_rng(3)
    theta, target = qnet.init_params([0, 1]), qnet.init_params([0, 1])
    before = theta.copy()
    m, v, steps = np.zeros_like(theta), np.zeros_like(theta), np.zeros(2, dtype=np.int64)
    obs, act, rew, nxt, term = (np.stack([x, x]) for x in batch(rng))
    qnet.ddqn_update(theta, target, m, v, steps, np.array([True, False]), obs, act, rew, nxt, term,
                     0.9, 1e-3, False, np.zeros(2))
    assert not np.array_equal(theta[0], before[0])
    np.testing.assert_array_equal(theta[1], before[1])
    assert steps.tolist() == [1, 0]
