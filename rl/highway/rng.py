"""splitmix64 random streams, one per environment or agent, usable inside numba kernels.

A stream is a single ``uint64`` state in an array; drawing advances it in place. Results depend only
on the seed and the number of draws, never on threads or batch layout.

>>> import numpy as np
>>> state = np.array([seed_state(7)])
>>> a = uniform(state, 0); b = uniform(state, 0)
>>> 0.0 <= a < 1.0 and a != b
True
"""

from __future__ import annotations

import numba as nb
import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_INV_2_53 = 1.0 / 9007199254740992.0
_MASK64 = 0xFFFFFFFFFFFFFFFF


@nb.njit(inline="always", cache=True)
def uniform(states, i):
    """Next uniform float in [0, 1) from stream ``states[i]`` (advances it)."""
    z = states[i] + _GOLDEN
    states[i] = z
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    z = z ^ (z >> _S31)
    return float(z >> _S11) * _INV_2_53


@nb.njit(inline="always", cache=True)
def randint(states, i, n):
    """Next integer in ``[0, n)`` from stream ``states[i]``."""
    return min(int(uniform(states, i) * n), n - 1)


def seed_state(seed: int, stream: int = 0) -> np.uint64:
    """Initial state of stream number ``stream`` for ``seed`` (any Python ints).

    Different ``stream`` values give independent streams for the same seed (the simulator uses 0,
    the agents' exploration and replay sampling use others).
    """
    z = (int(seed) * 0x9E3779B97F4A7C15 + (int(stream) + 1) * 0x632BE59BD9B4E019) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return np.uint64(z ^ (z >> 31))
