"""Compiled small-batch inference for a frozen predictor (the safe agent's inner loop).

At batch 1 the eager ``nn.GRU`` spends most of its ~0.5 ms dispatching per-timestep kernels; the
arithmetic is only ~0.2 MFLOP. These numba kernels run the same equations (PyTorch's gate order and
formulas, float32) in plain loops, so a window costs its arithmetic and nothing else. Large batches
stay on torch, whose BLAS uses both cores (:meth:`FrozenPredictor.predict` picks by batch size).
The kernels are checked against the torch model in the tests.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .model import OUTPUT_DEAD_ZONE, StatePredictor


class CompiledPredictor:
    """Numpy copies of a :class:`StatePredictor`'s tensors and a forward pass over them."""

    def __init__(self, model: StatePredictor) -> None:
        sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.state_dict().items()}
        cfg = model.config
        self.cell, self.horizon = cfg.cell, cfg.horizon
        self.layers = [(sd[f"encoder.weight_ih_l{i}"], sd[f"encoder.weight_hh_l{i}"],
                        sd[f"encoder.bias_ih_l{i}"], sd[f"encoder.bias_hh_l{i}"]) for i in range(cfg.layers)]
        self.head_w, self.head_b = sd["head.weight"], sd["head.bias"]
        self.mean, self.std, self.delta_std = sd["state_mean"], sd["state_std"], sd["delta_std"]
        self.step_s = sd["step_s"][:, 0].copy()
        self.range_m = np.float32(model.sensing_range_m)
        self.risk_w, self.risk_b = sd.get("risk_head.weight"), sd.get("risk_head.bias")
        self.mode_w, self.mode_b = sd.get("mode_head.weight"), sd.get("mode_head.bias")
        rows = self.horizon * len(self.mean)
        self.mode_heads = [(self.head_w[m * rows:(m + 1) * rows], self.head_b[m * rows:(m + 1) * rows])
                           for m in range(cfg.modes)]

    def _encode(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        x = _features(states, actions, self.mean, self.std, self.range_m)
        for w_ih, w_hh, b_ih, b_hh in self.layers:
            x = (_gru_layer if self.cell == "gru" else _lstm_layer)(x, w_ih, w_hh, b_ih, b_hh)
        return x

    def predict(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, k, 20)`` physical predictions, identical (to float32 rounding) to the torch model."""
        states = np.ascontiguousarray(states, dtype=np.float32)
        return self._point(self._encode(states, np.ascontiguousarray(actions, dtype=np.int64)), states)

    def _point(self, x: np.ndarray, states: np.ndarray) -> np.ndarray:
        """The point prediction from an encoding: the only trajectory, or the most probable one."""
        dead_zone = np.float32(OUTPUT_DEAD_ZONE)
        outs = [_head(x, states, w, b, self.delta_std, self.step_s, self.range_m, dead_zone)
                for w, b in self.mode_heads]
        if len(outs) == 1:
            return outs[0]
        top = _linear_last(x, self.mode_w, self.mode_b).argmax(axis=1)
        return np.stack(outs, axis=1)[np.arange(len(top)), top]

    def predict_risk(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(n, k + 1)`` risk-head probabilities (the model must have a risk head)."""
        return self.predict_with_risk(states, actions)[1]

    def predict_with_risk(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` and :meth:`predict_risk` from one encoding of the windows."""
        if self.risk_w is None:
            raise ValueError("this predictor has no risk head")
        states = np.ascontiguousarray(states, dtype=np.float32)
        x = self._encode(states, np.ascontiguousarray(actions, dtype=np.int64))
        risk = _linear_last(x, self.risk_w, self.risk_b)
        return self._point(x, states), (1.0 / (1.0 + np.exp(-risk))).astype(np.float32)


@nb.njit(cache=True, fastmath=True)
def _features(states, actions, mean, std, range_m):  # pragma: no cover - compiled
    n, h, d = states.shape
    out = np.zeros((n, h, d + 6 + 8), dtype=np.float32)
    for b in range(n):
        for t in range(h):
            for f in range(d):
                out[b, t, f] = (states[b, t, f] - mean[f]) / std[f]
            for s in range(6):
                out[b, t, d + s] = 1.0 if abs(states[b, t, 2 + 3 * s]) < range_m else 0.0
            a = min(max(actions[b, t], 0), 7)
            out[b, t, d + 6 + a] = 1.0
    return out


@nb.njit(cache=True, fastmath=True, inline="always")
def _sigmoid(v):  # pragma: no cover - compiled
    return 1.0 / (1.0 + math.exp(-v))


@nb.njit(cache=True, fastmath=True)
def _matvec(w, bias, x, out):  # pragma: no cover - compiled
    for r in range(w.shape[0]):
        acc = bias[r]
        for c in range(w.shape[1]):
            acc += w[r, c] * x[c]
        out[r] = acc


@nb.njit(cache=True, fastmath=True)
def _gru_layer(x, w_ih, w_hh, b_ih, b_hh):  # pragma: no cover - compiled
    n, steps, _ = x.shape
    hid = w_hh.shape[1]
    out = np.empty((n, steps, hid), dtype=np.float32)
    gi = np.empty(3 * hid, dtype=np.float32)
    gh = np.empty(3 * hid, dtype=np.float32)
    for b in range(n):
        hs = np.zeros(hid, dtype=np.float32)
        for t in range(steps):
            _matvec(w_ih, b_ih, x[b, t], gi)
            _matvec(w_hh, b_hh, hs, gh)
            for j in range(hid):
                r = _sigmoid(gi[j] + gh[j])
                z = _sigmoid(gi[hid + j] + gh[hid + j])
                cand = math.tanh(gi[2 * hid + j] + r * gh[2 * hid + j])
                hs[j] = (1.0 - z) * cand + z * hs[j]
            out[b, t] = hs
    return out


@nb.njit(cache=True, fastmath=True)
def _lstm_layer(x, w_ih, w_hh, b_ih, b_hh):  # pragma: no cover - compiled
    n, steps, _ = x.shape
    hid = w_hh.shape[1]
    out = np.empty((n, steps, hid), dtype=np.float32)
    gi = np.empty(4 * hid, dtype=np.float32)
    gh = np.empty(4 * hid, dtype=np.float32)
    for b in range(n):
        hs = np.zeros(hid, dtype=np.float32)
        cs = np.zeros(hid, dtype=np.float32)
        for t in range(steps):
            _matvec(w_ih, b_ih, x[b, t], gi)
            _matvec(w_hh, b_hh, hs, gh)
            for j in range(hid):
                i = _sigmoid(gi[j] + gh[j])
                f = _sigmoid(gi[hid + j] + gh[hid + j])
                g = math.tanh(gi[2 * hid + j] + gh[2 * hid + j])
                o = _sigmoid(gi[3 * hid + j] + gh[3 * hid + j])
                cs[j] = f * cs[j] + i * g
                hs[j] = o * math.tanh(cs[j])
            out[b, t] = hs
    return out


@nb.njit(cache=True, fastmath=True)
def _head(x, states, w, bias, delta_std, step_s, range_m, dead_zone):  # pragma: no cover - compiled
    n, h, d = states.shape
    k = step_s.shape[0]
    raw = np.empty(w.shape[0], dtype=np.float32)
    out = np.empty((n, k, d), dtype=np.float32)
    for b in range(n):
        _matvec(w, bias, x[b, h - 1], raw)
        for i in range(raw.shape[0]):  # softshrink
            raw[i] = raw[i] - dead_zone if raw[i] > dead_zone else raw[i] + dead_zone \
                if raw[i] < -dead_zone else 0.0
        for j in range(k):
            for f in range(d):
                out[b, j, f] = states[b, h - 1, f] + raw[j * d + f] * delta_std[j, f]
            for s in range(6):
                dx = states[b, h - 1, 2 + 3 * s]
                if abs(dx) < range_m:
                    out[b, j, 2 + 3 * s] += step_s[j] * states[b, h - 1, 3 + 3 * s]
    return out


@nb.njit(cache=True, fastmath=True)
def _linear_last(x, w, bias):  # pragma: no cover - compiled
    n, h = x.shape[0], x.shape[1]
    out = np.empty((n, w.shape[0]), dtype=np.float32)
    for b in range(n):
        _matvec(w, bias, x[b, h - 1], out[b])
    return out
