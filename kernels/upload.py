"""Uploads of host arrays into the field containers, one kernel per container.

A field's ``from_numpy`` is a Taichi kernel of its own for every field it fills
(compiled per field, and rebuilt in Python at every process start); the engine
fills a dozen fields when it sets up, so it uses these instead: one kernel call per
container, which copies every array given (numpy arrays of the field's dtype and
shape, whole capacity, values copied bit for bit). Each function checks the shapes
first, as ``from_numpy`` does: the kernels do not.
"""

from typing import TYPE_CHECKING, Any, Iterable

import taichi as ti

if TYPE_CHECKING:         # the package's kernels import only Taichi at run time
    import numpy as np

nd = ti.types.ndarray()


@ti.kernel
def _graph_rows(g: ti.template(), level_off: nd, clo: nd, chi: nd, parent: nd, level: nd,
                size: nd, r: nd):
    """The layer graph's rows (kernels.fields.GraphFields): ``level_off`` (MAX_LEVELS +
    2,) int32; clo, chi, parent, level (cap,) int32; size, r (cap,) of the float type."""
    for m in range(level_off.shape[0]):
        g.level_off[m] = level_off[m]
    for k in range(clo.shape[0]):
        g.clo[k] = clo[k]
        g.chi[k] = chi[k]
        g.parent[k] = parent[k]
        g.level[k] = level[k]
        g.size[k] = size[k]
        g.r[k] = r[k]


@ti.kernel
def _metric_blocks(mp: ti.template(), blk_lo: nd, blk_hi: nd, blk_level: nd,
                   level_blk: nd):
    """The layer metrics' node blocks (kernels.fields.MetricFields): blk_lo, blk_hi,
    blk_level (max_node_blocks,) int32 and level_blk (MAX_LEVELS + 2,) int32; and the
    histograms' bin count ``n_bins``."""
    for b in range(blk_lo.shape[0]):
        mp.blk_lo[b] = blk_lo[b]
        mp.blk_hi[b] = blk_hi[b]
        mp.blk_level[b] = blk_level[b]
    for m in range(level_blk.shape[0]):
        mp.level_blk[m] = level_blk[m]
    mp.n_bins[None] = mp.node_hist.shape[1]


@ti.kernel
def _swarm_state(sw: ti.template(), x: nd, v: nd, psi: nd):
    """Positions and velocities (cap, dim) and yaws (cap,), of the float type, into
    sw.x, sw.v, sw.psi (kernels.fields.SwarmFields)."""
    for i in range(psi.shape[0]):
        sw.x[i] = ti.Vector([x[i, d] for d in ti.static(range(sw.dim))])
        sw.v[i] = ti.Vector([v[i, d] for d in ti.static(range(sw.dim))])
        sw.psi[i] = psi[i]


@ti.kernel
def _slots_and_obstacles(sw: ti.template(), od: ti.template(), sub: nd, disc: nd, floor: nd):
    """Each slot's group (cap,) int32 into sw.sub; the obstacle rows (MAX_DISCS, 3 or 5)
    and the floor (2,), of the float type, into od.disc and od.floor
    (kernels.fields.ObstacleFields)."""
    for i in range(sub.shape[0]):
        sw.sub[i] = sub[i]
    for q in range(disc.shape[0]):
        od.disc[q] = ti.Vector([disc[q, c] for c in ti.static(range(od.disc.n))])
    for _ in range(1):
        od.floor[None] = ti.Vector([floor[0], floor[1]])


def field_shape(fld: Any) -> tuple[int, ...]:
    """The numpy shape of a field: its shape, then a vector's length."""
    return tuple(fld.shape) + ((fld.n,) if isinstance(fld, ti.MatrixField) else ())


def check_shapes(pairs: Iterable[tuple[Any, "np.ndarray"]]) -> None:
    """Raise ValueError unless every (field, array) pair has the same shape."""
    for fld, arr in pairs:
        if tuple(arr.shape) != field_shape(fld):
            raise ValueError(f"upload: an array of shape {tuple(arr.shape)} for a field of "
                             f"shape {field_shape(fld)}")


def graph_rows(g: Any, level_off: "np.ndarray", clo: "np.ndarray", chi: "np.ndarray",
               parent: "np.ndarray", level: "np.ndarray", size: "np.ndarray",
               r: "np.ndarray") -> None:
    """:func:`_graph_rows` after the shape check."""
    check_shapes(((g.level_off, level_off), (g.clo, clo), (g.chi, chi), (g.parent, parent),
                  (g.level, level), (g.size, size), (g.r, r)))
    _graph_rows(g, level_off, clo, chi, parent, level, size, r)


def metric_blocks(mp: Any, blk_lo: "np.ndarray", blk_hi: "np.ndarray", blk_level: "np.ndarray",
                  level_blk: "np.ndarray") -> None:
    """:func:`_metric_blocks` after the shape check."""
    check_shapes(((mp.blk_lo, blk_lo), (mp.blk_hi, blk_hi), (mp.blk_level, blk_level),
                  (mp.level_blk, level_blk)))
    _metric_blocks(mp, blk_lo, blk_hi, blk_level, level_blk)


def swarm_state(sw: Any, x: "np.ndarray", v: "np.ndarray", psi: "np.ndarray") -> None:
    """:func:`_swarm_state` after the shape check."""
    check_shapes(((sw.x, x), (sw.v, v), (sw.psi, psi)))
    _swarm_state(sw, x, v, psi)


def slots_and_obstacles(sw: Any, od: Any, sub: "np.ndarray", disc: "np.ndarray",
                        floor: "np.ndarray") -> None:
    """:func:`_slots_and_obstacles` after the shape check."""
    check_shapes(((sw.sub, sub), (od.disc, disc), (od.floor, floor)))
    _slots_and_obstacles(sw, od, sub, disc, floor)
