"""The Q-network of the paper's Table I (20 -> 100 -> 100 -> 8, leaky ReLU) for a stack of agents, in numba.

The experiments train several independent agents (variants x seeds). Their parameters are stacked,
one row per agent, in a flat float32 array ``theta[a]``; a layer is a view into that row. Forward,
backward and the Adam step are written out by hand and compiled together, so one call updates every
agent (``prange`` over agents) with no Python or autograd overhead per operation; the tests check the
result against torch autograd and ``torch.optim.Adam``.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from safelane.core.definitions import N_ACTIONS, STATE_DIM

HIDDEN = 100
"""Width of both hidden layers (the paper's Table I)."""
LEAKY_SLOPE = 0.01
"""Negative slope of the leaky ReLU (torch's default)."""
LAYER_SHAPES = ((STATE_DIM, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, N_ACTIONS))
"""(fan_in, fan_out) of the three linear layers."""


class Layout(NamedTuple):
    """Offsets of each weight matrix and bias vector inside a flat parameter row."""

    w_offsets: tuple[int, int, int]
    """Start of W1, W2, W3 (stored ``fan_in x fan_out``, row-major)."""
    b_offsets: tuple[int, int, int]
    """Start of b1, b2, b3."""
    size: int
    """Parameters per agent."""


def _layout() -> Layout:
    w, b, pos = [], [], 0
    for fan_in, fan_out in LAYER_SHAPES:
        w.append(pos)
        pos += fan_in * fan_out
        b.append(pos)
        pos += fan_out
    return Layout(tuple(w), tuple(b), pos)


LAYOUT = _layout()
N_PARAMS = LAYOUT.size
_W1, _W2, _W3 = LAYOUT.w_offsets
_B1, _B2, _B3 = LAYOUT.b_offsets
_I, _H, _O = STATE_DIM, HIDDEN, N_ACTIONS


_BLAS_LIMITED = False


def single_threaded_blas() -> None:
    """Pin the BLAS that numba's ``np.dot`` calls (scipy's OpenBLAS) to one thread, once per process.

    The kernels parallelize over agents with numba's threads; a multi-threaded BLAS inside each of
    them oversubscribes the cores (9 agents' update went from 1.1 ms to 10.8 ms on 2 cores, and one
    agent's from 190 to 280 us). Called by every user of the network before its first step.
    """
    global _BLAS_LIMITED
    if _BLAS_LIMITED:
        return
    import scipy.linalg.cython_blas  # noqa: F401  (load the library before limiting it)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")
    _BLAS_LIMITED = True


def init_params(seeds: list[int]) -> np.ndarray:
    """Fresh parameters ``(A, N_PARAMS) float32``, one row per seed (torch.nn.Linear's init).

    Weights and biases are uniform in ``(-1/sqrt(fan_in), 1/sqrt(fan_in))``.
    """
    theta = np.empty((len(seeds), N_PARAMS), dtype=np.float32)
    for a, seed in enumerate(seeds):
        rng = np.random.default_rng([int(seed), 0x51])
        for (fan_in, fan_out), w, b in zip(LAYER_SHAPES, LAYOUT.w_offsets, LAYOUT.b_offsets,
                                           strict=True):
            bound = 1.0 / np.sqrt(fan_in)
            theta[a, w:w + fan_in * fan_out] = rng.uniform(-bound, bound, fan_in * fan_out)
            theta[a, b:b + fan_out] = rng.uniform(-bound, bound, fan_out)
    return theta


def layer_views(row: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W, b) views of one agent's parameter row, W shaped ``(fan_in, fan_out)``."""
    return [(row[w:w + i * o].reshape(i, o), row[b:b + o])
            for (i, o), w, b in zip(LAYER_SHAPES, LAYOUT.w_offsets, LAYOUT.b_offsets, strict=True)]


# --- compiled pieces ---------------------------------------------------------------------------
_JIT = {"cache": True, "fastmath": True, "error_model": "numpy"}
"""numba options of every kernel here: numpy's error model (no Python division checks) lets the
element loops vectorize; the Adam loop ran 4.5x faster with it."""

@nb.njit(inline="always", **_JIT)
def _leaky_grad_(delta, z):
    """Multiply ``delta`` in place by the leaky ReLU's derivative at ``z``."""
    d, zf = delta.ravel(), z.ravel()
    for k in range(d.shape[0]):
        if zf[k] <= 0:
            d[k] *= np.float32(LEAKY_SLOPE)


@nb.njit(inline="always", **_JIT)
def _bias_leaky_(z, b, h):
    """``z += b`` (row-wise) and ``h = leaky_relu(z)``, in one pass."""
    slope = np.float32(LEAKY_SLOPE)
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            zij = z[i, j] + b[j]
            z[i, j] = zij
            h[i, j] = zij * slope if zij < 0 else zij


@nb.njit(**_JIT)
def _forward(row, x):
    """Q-values, pre-activations and activations of one agent for a batch ``x (n, 20)``.

    Each product is written in place (``np.dot``'s ``out``) and its bias and activation added in one
    pass: no temporary arrays but the outputs.
    """
    n = x.shape[0]
    z1, h1 = np.empty((n, _H), dtype=np.float32), np.empty((n, _H), dtype=np.float32)
    np.dot(x, row[_W1:_B1].reshape(_I, _H), z1)
    _bias_leaky_(z1, row[_B1:_W2], h1)
    z2, h2 = np.empty((n, _H), dtype=np.float32), np.empty((n, _H), dtype=np.float32)
    np.dot(h1, row[_W2:_B2].reshape(_H, _H), z2)
    _bias_leaky_(z2, row[_B2:_W3], h2)
    q = np.empty((n, _O), dtype=np.float32)
    np.dot(h2, row[_W3:_B3].reshape(_H, _O), q)
    b3 = row[_B3:]
    for i in range(n):
        for j in range(_O):
            q[i, j] += b3[j]
    return q, z1, h1, z2, h2


def q_values(theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Q-values ``(A, n, 8)`` of every agent ``a`` for its observations ``obs[a] (n, 20)``."""
    single_threaded_blas()
    return _q_values(theta, np.ascontiguousarray(obs, dtype=np.float32))


@nb.njit(parallel=True, **_JIT)
def _q_values(theta, obs):
    out = np.empty((obs.shape[0], obs.shape[1], _O), dtype=np.float32)
    for a in nb.prange(obs.shape[0]):
        out[a] = _forward(theta[a], np.ascontiguousarray(obs[a]))[0]
    return out


@nb.njit(**_JIT)
def _loss_grad(q, actions, targets, huber):
    """Loss of ``Q(s, a)`` against ``targets`` (MSE or Huber) and its gradient w.r.t. ``q``."""
    n = actions.shape[0]
    dq = np.zeros((n, _O), dtype=np.float32)
    loss = 0.0
    for i in range(n):
        err = q[i, actions[i]] - targets[i]
        if huber and abs(err) > 1.0:
            loss += abs(err) - 0.5
            dq[i, actions[i]] = (1.0 if err > 0 else -1.0) / n
        elif huber:
            loss += 0.5 * err * err
            dq[i, actions[i]] = err / n
        else:
            loss += err * err
            dq[i, actions[i]] = 2.0 * err / n
    return loss / n, dq


@nb.njit(inline="always", **_JIT)
def _column_sums(a, out):
    """``out = a.sum(axis=0)`` for a 2-D ``a``, rows added in order."""
    out[:] = 0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[j] += a[i, j]


@nb.njit(**_JIT)
def _backward(row, x, z1, h1, z2, h2, dq, grad):
    """Back-propagate ``dq`` through the network, writing the gradient row into ``grad``.

    The weight gradients are written in place into ``grad`` (``np.dot``'s ``out``).
    """
    np.dot(h2.T, dq, grad[_W3:_B3].reshape(_H, _O))
    _column_sums(dq, grad[_B3:])
    d2 = np.dot(dq, row[_W3:_B3].reshape(_H, _O).T)
    _leaky_grad_(d2, z2)
    np.dot(h1.T, d2, grad[_W2:_B2].reshape(_H, _H))
    _column_sums(d2, grad[_B2:_W3])
    d1 = np.dot(d2, row[_W2:_B2].reshape(_H, _H).T)
    _leaky_grad_(d1, z1)
    np.dot(x.T, d1, grad[_W1:_B1].reshape(_I, _H))
    _column_sums(d1, grad[_B1:_W2])


@nb.njit(**_JIT)
def _adam(row, grad, m, v, step, lr, beta1, beta2, eps):
    """torch.optim.Adam's update (no weight decay, no amsgrad) of one parameter row in place."""
    inv_bc2_sqrt = np.float32(1.0 / np.sqrt(1.0 - beta2 ** step))
    step_size = np.float32(lr / (1.0 - beta1 ** step))
    b1, b2 = np.float32(beta1), np.float32(beta2)
    c1, c2, e = np.float32(1.0 - beta1), np.float32(1.0 - beta2), np.float32(eps)
    for k in range(row.shape[0]):
        g = grad[k]
        mk = b1 * m[k] + c1 * g
        vk = b2 * v[k] + c2 * g * g
        m[k] = mk
        v[k] = vk
        row[k] -= step_size * mk / (np.sqrt(vk) * inv_bc2_sqrt + e)


def double_dqn_targets(rewards, next_q_online, next_q_target, terminal, gamma, out):
    """Double-DQN targets ``y = r + gamma * Q_target(s', argmax_a Q_online(s', a))``, ``y = r`` if terminal.

    Plain loops, so numpy callers and the compiled update share this one definition.

    >>> import numpy as np
    >>> y = double_dqn_targets(np.array([1.0, -10.0]), np.array([[0.0, 2.0], [5.0, 1.0]]),
    ...                        np.array([[7.0, 3.0], [4.0, 4.0]]), np.array([False, True]), 0.9,
    ...                        np.empty(2))
    >>> [round(float(v), 6) for v in y]
    [3.7, -10.0]
    """
    for i in range(rewards.shape[0]):
        best = np.argmax(next_q_online[i])
        out[i] = rewards[i] if terminal[i] else rewards[i] + gamma * next_q_target[i, best]
    return out


_targets = nb.njit(**_JIT)(double_dqn_targets)


@nb.njit(**_JIT)
def _update_one(row, target_row, m, v, step, obs, actions, rewards, next_obs, terminal, gamma, lr,
                huber, grad):
    n = obs.shape[0]
    # One online pass over [s; s'] (the gradient needs s, the double-DQN argmax needs s').
    both = np.empty((2 * n, _I), dtype=np.float32)
    both[:n] = obs
    both[n:] = next_obs
    q, z1, h1, z2, h2 = _forward(row, both)
    q_next_target = _forward(target_row, np.ascontiguousarray(next_obs))[0]
    y = _targets(rewards, q[n:], q_next_target, terminal, np.float32(gamma),
                 np.empty(n, dtype=np.float32))
    loss, dq = _loss_grad(q[:n], actions, y, huber)
    _backward(row, both[:n], z1[:n], h1[:n], z2[:n], h2[:n], dq, grad)
    _adam(row, grad, m, v, step, lr, 0.9, 0.999, 1e-8)
    return loss


@nb.njit(parallel=True, **_JIT)
def ddqn_update(theta, target, adam_m, adam_v, steps, active, obs, actions, rewards, next_obs,
                terminal, gamma, lr, huber, losses):
    """One double-DQN gradient step for every active agent on its batch (``obs[a]`` etc.).

    ``steps[a]`` counts agent a's Adam steps (incremented here); ``losses[a]`` receives its loss.
    """
    grad = np.zeros((theta.shape[0], theta.shape[1]), dtype=np.float32)
    for a in nb.prange(theta.shape[0]):
        if not active[a]:
            continue
        steps[a] += 1
        losses[a] = _update_one(theta[a], target[a], adam_m[a], adam_v[a], steps[a], obs[a],
                                actions[a], rewards[a], next_obs[a], terminal[a], gamma, lr, huber,
                                grad[a])
