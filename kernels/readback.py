"""Copies of a field's first rows into host arrays, as float64.

A field's ``to_numpy`` copies its whole capacity with a kernel that loops over the
field's cells, which Taichi always hands to its thread pool; these copy the first
``n`` rows in a range loop (serial on one thread: ``taichi_swarm.backend``), and
float32 -> float64 is exact, so the values are those of ``to_numpy().astype``.
"""

from typing import TYPE_CHECKING, Any

import taichi as ti

if TYPE_CHECKING:
    import numpy as np


@ti.kernel
def vector_rows(src: ti.template(), out: ti.types.ndarray(), n: ti.i32):
    """out[i, d] = src[i][d] for i < n: ``src`` a vector field, ``out`` (>= n, src.n)
    float64."""
    for i in range(n):
        for d in ti.static(range(src.n)):
            out[i, d] = ti.cast(src[i][d], ti.f64)


@ti.kernel
def scalar_rows(src: ti.template(), out: ti.types.ndarray(), n: ti.i32):
    """out[i] = src[i] for i < n: ``src`` a scalar field, ``out`` (>= n,) float64."""
    for i in range(n):
        out[i] = ti.cast(src[i], ti.f64)


def rows(src: Any, n: int) -> "np.ndarray":
    """(n, src.n) or (n,) float64: the first ``n`` rows of a vector or scalar field (of
    one axis, as the engine's per-slot fields)."""
    import numpy as np

    shape = src.shape
    if n < 0 or n > shape[0]:
        raise ValueError(f"rows: n must be in [0, {shape[0]}], got {n}")
    if getattr(src, "m", 1) != 1:
        raise ValueError("rows: a scalar or vector field, not a matrix field")
    if hasattr(src, "n"):                      # a vector field
        out = np.empty((n, src.n), np.float64)
        if n:
            vector_rows(src, out, n)
    else:
        out = np.empty(n, np.float64)
        if n:
            scalar_rows(src, out, n)
    return out
