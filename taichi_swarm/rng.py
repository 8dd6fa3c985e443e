"""Counter-based random numbers: a pure function of (seed, stream, index).

Every random draw in a run (initial positions, initial yaws, which UAVs a
fault removes) is ``uniform(seed, stream, index)``, so results do not depend
on thread count, chunking or call order. The hash is SplitMix64's finaliser
applied to a combination of the three counters.
"""

from __future__ import annotations

import numpy as np

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)

#: streams used by the engine
STREAM_X = 1
STREAM_Y = 2
STREAM_YAW = 3
STREAM_FAULT = 4
STREAM_CELL = 5
STREAM_Z = 6


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def stream_key(seed: int, stream: int) -> int:
    """The key of (seed, stream) that :func:`hash64` mixes with each index (kernels that
    draw the same numbers take it as an argument)."""
    with np.errstate(over="ignore"):
        return int(_mix(np.uint64(seed) * _GOLDEN + np.uint64(stream)))


def hash64(seed: int, stream: int, index: np.ndarray) -> np.ndarray:
    """(k,) uint64 hash of (seed, stream, index)."""
    with np.errstate(over="ignore"):
        idx = np.asarray(index, dtype=np.uint64)
        return _mix(np.uint64(stream_key(seed, stream)) ^ _mix(idx + _GOLDEN))


def uniform(seed: int, stream: int, index: np.ndarray) -> np.ndarray:
    """(k,) float64 uniform on [0, 1), from the top 53 bits of the hash."""
    return (hash64(seed, stream, index) >> np.uint64(11)).astype(np.float64) * 2.0**-53
