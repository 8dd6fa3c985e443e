"""Field containers, one per concern, allocated for a capacity ``cap >= n``.

Containers are pooled per capacity: a new simulation of the same capacity
class reuses the fields of a finished one, so kernels (which compile once
per set of template fields) are not compiled again.

Node layout: the level-1..L nodes of the layer graph share flat arrays;
level m occupies ``level_off[m] : level_off[m+1]`` (``level_off[1] = 0``).
For a level-1 node, children ``clo:chi`` are UAV slots; for a level-m node
(m >= 2) they are flat node indices of level m-1.
"""

from __future__ import annotations

import taichi as ti

MAX_LEVELS = 64
HIST_BINS = 160          # 8 bins per decade from 1e-12 (see kernels/metrics.py)
from taichi_swarm.config import MAX_DISCS  # noqa: E402  (one limit, checked by the config)


def capacity_for(n: int) -> int:
    """Power of two >= max(n, 1024): the capacity class of a swarm of n UAVs."""
    cap = 1024
    while cap < n:
        cap *= 2
    return cap


class SwarmFields:
    """Per-UAV state in hierarchy order: cap rows, the first n in use.

    x, v: (cap,) vec2 [m], [m/s]; psi: (cap,) yaw [rad]; f1: layer-1 force;
    f: total formation force of the last evaluation; sub: level-1 node of the
    UAV (-1 for a frozen UAV, which stays in place as an obstacle);
    ke, w_obs, dmin, near: per-UAV metric terms of the last metrics pass.
    """

    def __init__(self, cap: int):
        self.cap = cap
        vec = ti.types.vector(2, float)
        self.x = ti.field(vec, cap)
        self.v = ti.field(vec, cap)
        self.psi = ti.field(float, cap)
        self.f1 = ti.field(vec, cap)
        self.f = ti.field(vec, cap)
        self.sub = ti.field(ti.i32, cap)
        self.ke = ti.field(float, cap)
        self.w_obs = ti.field(float, cap)
        self.dmin = ti.field(float, cap)
        self.near = ti.field(ti.i32, cap)
        # 0-d reduction targets (0-d fields get thread-local reduction on the CPU)
        self.max_speed = ti.field(float, ())
        self.n_nonfinite = ti.field(ti.i32, ())
        self.max_yaw_dev = ti.field(float, ())


class GraphFields:
    """Per-node data of the layer graph (levels 1..L, flat), capacity cap."""

    def __init__(self, cap: int):
        self.cap = cap
        vec = ti.types.vector(2, float)
        self.X = ti.field(vec, cap)          # centroid [m]
        self.size = ti.field(float, cap)     # UAVs below the node
        self.clo = ti.field(ti.i32, cap)
        self.chi = ti.field(ti.i32, cap)
        self.parent = ti.field(ti.i32, cap)  # flat index of the parent, -1 for the root
        self.r = ti.field(float, cap)        # desired distance among this node's children [m]
        self.F = ti.field(vec, cap)          # layer force on this node from its siblings
        self.Facc = ti.field(vec, cap)       # sum of F over the node and its ancestors
        self.S = ti.field(vec, cap)          # (sum sin, sum cos) of the yaws of its UAVs
        self.MMu = ti.field(vec, cap)        # direction (sin, cos) of the mean of means (concurrent)
        self.mu = ti.field(float, cap)       # consensus target of this group [rad]
        self.tgt = ti.field(float, cap)      # target of the active layer, pushed down [rad]
        self.err_max = ti.field(float, cap)  # over pairs of this node's children: max |D - r|
        self.err_sum = ti.field(float, cap)
        self.energy = ti.field(float, cap)   # sum of weighted pair potentials
        self.level = ti.field(ti.i32, cap)   # level m of the node


class GridFields:
    """Neighbour grid (see kernels/grid.py): T = BUCKETS_PER_UAV * cap buckets."""

    BLOCK = 1024
    BUCKETS_PER_UAV = 1

    def __init__(self, cap: int):
        T = self.T = self.BUCKETS_PER_UAV * cap
        self.count = ti.field(ti.i32, T)
        self.start = ti.field(ti.i32, T + 1)
        self.bsum = ti.field(ti.i32, T // self.BLOCK)
        self.key = ti.field(ti.i32, cap)
        self.slot = ti.field(ti.i32, cap)
        self.sorted = ti.field(ti.i32, cap)
        self.meta = ti.field(ti.i32, 8)   # [dense?, cx0, cy0, nx, ny, -, -, -]
        self.fmeta = ti.field(float, 2)   # [1 / cell side]
        self.box = ti.field(ti.types.vector(4, float), cap // self.BLOCK + 1)


class MetricFields:
    """Block partials of the metric reductions (see kernels/metrics.py)."""

    def __init__(self, cap: int, block: int):
        from .metrics import N_UAV_COLS

        self.BLOCK = block
        nb = cap // block + 1
        self.uav = ti.field(ti.f64, (nb, N_UAV_COLS))
        self.node = ti.field(ti.f64, (MAX_LEVELS, nb, 3))
        # log-binned histograms (integer counts: order-free) of |D - r| per layer
        # and of each UAV's yaw deviation from the mean, for percentiles
        self.err_hist = ti.field(ti.i32, (MAX_LEVELS, HIST_BINS))
        self.yaw_hist = ti.field(ti.i32, HIST_BINS)


class ObstacleFields:
    """Static discs: (cx, cy, radius) rows."""

    def __init__(self) -> None:
        self.disc = ti.field(ti.types.vector(3, float), MAX_DISCS)


class FieldSet:
    """All containers of one simulation."""

    def __init__(self, cap: int):
        self.cap = cap
        self.swarm = SwarmFields(cap)
        self.graph = GraphFields(cap)
        self.grid = GridFields(cap)
        self.obstacles = ObstacleFields()
        self.metrics = MetricFields(cap, 4096 if _on_cpu() else 256)
        self.in_use = False


def _on_cpu() -> bool:
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)


_pool: dict[tuple[int, int], list[FieldSet]] = {}


def acquire(n: int) -> FieldSet:
    """A free FieldSet of capacity class ``capacity_for(n)`` (new if none is free)."""
    from taichi_swarm.backend import current_backend

    cap = capacity_for(n)
    key = (cap, id(current_backend()))
    for fs in _pool.setdefault(key, []):
        if not fs.in_use:
            fs.in_use = True
            return fs
    fs = FieldSet(cap)
    fs.in_use = True
    _pool[key].append(fs)
    return fs


def release(fs: FieldSet) -> None:
    fs.in_use = False


def reset_pool() -> None:
    """Forget pooled fields (call after ti.reset)."""
    _pool.clear()
