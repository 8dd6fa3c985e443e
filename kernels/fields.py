"""Field containers, one per concern, allocated for a capacity ``cap >= n``.

Containers are pooled per capacity by a :class:`FieldPool`, which the backend
object owns (one per ``ti.init``): a new simulation of the same capacity class
reuses the fields of a finished one, so kernels (which compile once per set of
template fields) are not compiled again.

Node layout: the level-1..L nodes of the layer graph share flat arrays;
level m occupies ``level_off[m] : level_off[m+1]`` (``level_off[1] = 0``).
For a level-1 node, children ``clo:chi`` are UAV slots; for a level-m node
(m >= 2) they are flat node indices of level m-1.
"""

from __future__ import annotations

import weakref
from typing import Any

import taichi as ti

from .limits import HIST_BINS, MAX_DISCS, MAX_LEVELS, SCAN_CHUNK  # noqa: F401  (re-exported)
from .limits import (FINE_CLASSES_ABOVE, capacity_for, power_of_two_for,  # noqa: F401
                     quarter_octave_for)


#: Above this many slots, the layer graph's container has its own class (quarter
#: octaves of its node count): a graph has at most half as many nodes as UAVs in groups
#: of three or more, and its container is a large part of the memory.
GRAPH_CLASSES_ABOVE = 1 << 18


class SwarmFields:
    """Per-UAV state in hierarchy order: cap rows, the first n in use.

    dim: 2 or 3, the space the UAVs fly in (kernels read it as ``ti.static(sw.dim)``);
    x, v: (cap,) vectors of ``dim`` floats [m], [m/s]; psi: (cap,) yaw about the
    vertical axis [rad];
    f: total formation force of the last evaluation; sub: level-1 node of the
    UAV (-1 for a frozen UAV, which stays in place as an obstacle);
    w_obs, dmin, near: per-UAV metric terms of the last metrics pass (obstacle energy
    [m^2/s^2 per unit mass], nearest UAV within r0 [m], near misses; the kinetic energy
    is read off v).
    """

    def __init__(self, cap: int, dim: int = 2):
        self.cap = cap
        self.dim = dim
        vec = ti.types.vector(dim, float)
        self.x = ti.field(vec, cap)
        self.v = ti.field(vec, cap)
        self.psi = ti.field(float, cap)
        self.f = ti.field(vec, cap)
        self.sub = ti.field(ti.i32, cap)
        self.w_obs = ti.field(float, cap)
        self.dmin = ti.field(float, cap)
        self.near = ti.field(ti.i32, cap)
        # 0-d reduction targets (0-d fields get thread-local reduction on the CPU)
        self.max_speed = ti.field(float, ())
        self.n_nonfinite = ti.field(ti.i32, ())
        self.max_yaw_dev = ti.field(float, ())


class GraphFields:
    """Per-node data of the layer graph (levels 1..L, flat), capacity cap; centroids and
    forces are vectors of ``dim`` floats, the yaw sums (sin, cos) pairs."""

    def __init__(self, cap: int, dim: int = 2):
        self.cap = cap
        self.dim = dim
        vec = ti.types.vector(dim, float)
        vec2 = ti.types.vector(2, float)
        self.X = ti.field(vec, cap)          # centroid [m]
        self.size = ti.field(float, cap)     # UAVs below the node
        self.clo = ti.field(ti.i32, cap)
        self.chi = ti.field(ti.i32, cap)
        self.parent = ti.field(ti.i32, cap)  # flat index of the parent, -1 for the root
        self.r = ti.field(float, cap)        # desired distance among this node's children [m]
        self.F = ti.field(vec, cap)          # layer force on this node from its siblings
        self.Facc = ti.field(vec, cap)       # sum of F over the node and its ancestors
        self.S = ti.field(vec2, cap)         # (sum sin, sum cos) of the yaws of its UAVs
        self.MMu = ti.field(vec2, cap)       # direction (sin, cos) of the mean of means (concurrent)
        self.mu = ti.field(float, cap)       # consensus target of this group [rad]
        self.tgt = ti.field(float, cap)      # target of the active layer, pushed down [rad]
        self.level = ti.field(ti.i32, cap)   # level m of the node
        self.level_off = ti.field(ti.i32, MAX_LEVELS + 2)   # level m: level_off[m]:level_off[m+1]


class GridFields:
    """Neighbour grid (see kernels/grid.py) in ``dim`` dimensions: T = BUCKETS_PER_UAV *
    (the power of two >= cap) buckets, of which a dense grid sizes its cells for
    TD = BUCKETS_PER_UAV * cap (the same below 2^20 slots, see :func:`capacity_for`)."""

    BLOCK = 1024
    BUCKETS_PER_UAV = 1

    def __init__(self, cap: int, dim: int = 2):
        self.dim = dim
        T = self.T = self.BUCKETS_PER_UAV * power_of_two_for(cap)
        self.TD = self.BUCKETS_PER_UAV * cap
        assert T & (T - 1) == 0, "the folded grid's bucket index is a mask: T a power of two"
        self.count = ti.field(ti.i32, T)
        self.start = ti.field(ti.i32, T + 1)
        self.bsum = ti.field(ti.i32, T // self.BLOCK)
        self.bsq = ti.field(ti.i64, T // self.BLOCK)   # per block: sum of squared counts
        self.csum = ti.field(ti.i32, T // self.BLOCK // SCAN_CHUNK + 1)   # the parallel scan
        self.csq = ti.field(ti.i64, T // self.BLOCK // SCAN_CHUNK + 1)
        self.gbox = ti.field(ti.types.vector(2 * dim, float), ())  # the combined box (lo, hi)
        self.key = ti.field(ti.i32, cap)
        self.slot = ti.field(ti.i32, cap)
        self.sorted = ti.field(ti.i32, cap)
        self.meta = ti.field(ti.i32, 8)   # [dense?, cx0, cy0, nx, ny, cz0, nz, blocks used]
        self.fmeta = ti.field(float, 3)   # [1 / cell side, the next folded side, slack]
        self.box = ti.field(ti.types.vector(2 * dim, float), cap // self.BLOCK + 1)
        self.moved = ti.field(ti.i32, cap // self.BLOCK + 1)   # grid_outdated's block flags
        self.kept_for: tuple | None = None   # what the grid was built for, while it may
                                             # be kept (taichi_swarm.simulation.Engine)
        self.folded = True       # whether the last build made a folded grid (True until a
                                 # build says)
        self.may_fold = False    # whether kernels compile the folded walk too, from the
                                 # builds so far (kernels/grid.py, record_mode)


class MetricFields:
    """Block partials of the metric reductions (see kernels/metrics.py).

    Per-UAV partials come in blocks of ``BLOCK`` consecutive slots (``uav_rows`` of
    them at most; the passes write them to a host array); the node
    partials in blocks of ``BLOCK`` nodes of one level (block b covers nodes
    ``blk_lo[b]:blk_hi[b]`` of level ``blk_level[b]``; level m's blocks are
    ``level_blk[m]:level_blk[m+1]``). Each node block has its own histogram row,
    and the yaw histogram has a row per ``HIST_GROUP`` UAV blocks, so no two
    threads ever count into the same bin. ``HIST_GROUP`` is 1 on a GPU (a thread
    per block); on the CPU it keeps the rows near ``CPU_HIST_ROWS``: fewer rows to
    zero and sum (at 2^20 UAVs 129 rather than 4097, 4.3 MB less). A plain loop hands
    its threads pieces of 512 iterations (257 rows had run on one thread), so the heavy
    passes over blocks and rows (the formation kernel's level-1 metric pass, the layer
    metrics, the deviation pass) spread them over the pieces (kernels/pieces.py).
    """

    CPU_HIST_ROWS = 128

    def __init__(self, cap: int, block: int):
        self.BLOCK = block
        nb = cap // block + 1
        self.HIST_GROUP = max(1, nb // self.CPU_HIST_ROWS) if _on_cpu() else 1
        self.max_node_blocks = nbn = cap // block + MAX_LEVELS + 1
        self.uav_rows = nb          # per-UAV partials: rows of the host array they go to
        self.uav_hist = ti.field(ti.i32, (-(-nb // self.HIST_GROUP), HIST_BINS))
        self.node = ti.field(ti.f64, (nbn, 3))
        self.node_hist = ti.field(ti.i32, (nbn, HIST_BINS))
        self.blk_lo = ti.field(ti.i32, nbn)
        self.blk_hi = ti.field(ti.i32, nbn)
        self.blk_level = ti.field(ti.i32, nbn)
        self.level_blk = ti.field(ti.i32, MAX_LEVELS + 2)
        # HIST_BINS, set with the node blocks (kernels/upload.py) and read by the kernels
        # that clear a row of node_hist: a run-time bound, so LLVM does not unroll the
        # row's 272 stores (which made a logged step's kernels compile 15-25% slower)
        self.n_bins = ti.field(ti.i32, ())


class ProximityFields:
    """The proximity-graph metrics (kernels/proximity.py): block partials and the
    union-find labels of the connected components."""

    def __init__(self, cap: int):
        self.BLOCK = metric_block(cap)
        self.part = ti.Vector.field(4, ti.f64, cap // self.BLOCK + 1)
        self.labels = ti.field(ti.i32, cap)


class HeadingFields:
    """The flat heading schedules' buffer: the next yaw of every slot (a synchronous update)."""

    def __init__(self, cap: int):
        self.psi_next = ti.field(float, cap)


class YawLaneFields:
    """The layered heading schedules' scratch (kernels/consensus.py): the sine and cosine
    of every slot's yaw in blocks of ``LANES`` consecutive slots (one vector row per
    block, so a block's values are computed and stored as one vector: on the CPU the
    polynomials run in SIMD lanes); per level-1 node (subgroup), 1 where the last
    update moved one of its yaws; and whether any moved. 12 bytes per slot (20 in
    float64)."""

    LANES = 8

    def __init__(self, cap: int):
        blocks = -(-cap // self.LANES)
        self.sin = ti.field(ti.types.vector(self.LANES, float), blocks)
        self.cos = ti.field(ti.types.vector(self.LANES, float), blocks)
        self.moved = ti.field(ti.i32, cap)      # (32 bits: every backend has them)
        self.any_moved = ti.field(ti.i32, ())   # (0-d: a thread-local reduction on the CPU)


class SwarmView:
    """A :class:`SwarmFields` whose x and v are other fields (what the controller knows,
    :mod:`.realism`); every other field is the swarm's. Kernels take it where they take
    the swarm."""

    def __init__(self, sw: SwarmFields, x, v):
        self.__dict__.update(vars(sw))
        self.x, self.v = x, v


class RealismFields:
    """Sensing, broadcast and gust state (see kernels/realism.py) for cap slots: a ring
    of ``depth`` broadcasts per slot and a ring of ``c_size`` node centroids."""

    def __init__(self, cap: int, depth: int, c_size: int, dim: int = 2):
        vec = ti.types.vector(dim, float)
        self.ids = ti.field(ti.i32, cap)
        self.ex = ti.field(vec, cap)
        self.ev = ti.field(vec, cap)
        self.held_x = ti.field(vec, cap)
        self.held_v = ti.field(vec, cap)
        self.held_age = ti.field(ti.i32, cap)
        self.ring_x = ti.field(vec, (depth, cap))
        self.ring_v = ti.field(vec, (depth, cap))
        self.ring_age = ti.field(ti.i32, (depth, cap))
        self.x_hat = ti.field(vec, cap)
        self.v_hat = ti.field(vec, cap)
        self.age = ti.field(ti.i32, cap)
        self.gust = ti.field(vec, cap)
        self.f_keep = ti.field(vec, cap)
        self.c_ring = ti.field(vec, max(c_size, 1))
        self.c_base = ti.field(ti.i32, MAX_LEVELS + 2)
        self.c_depth = ti.field(ti.i32, MAX_LEVELS + 2)
        self.c_first = ti.field(ti.i32, MAX_LEVELS + 2)
        self.part = ti.field(ti.f64, (cap // 1024 + 1, 2))


class ObstacleFields:
    """Static obstacles. In 2-D: discs, (cx, cy, radius) rows. In 3-D: (cx, cy, cz, radius,
    kind) rows, kind 0 a sphere and 1 a vertical cylinder (cz unused), and ``floor`` =
    (on?, z) of the ground plane."""

    def __init__(self, dim: int = 2) -> None:
        self.dim = dim
        self.disc = ti.field(ti.types.vector(3 if dim == 2 else 5, float), MAX_DISCS)
        self.floor = ti.field(ti.types.vector(2, float), ())


class FieldSet:
    """All containers of one simulation, in ``dim`` dimensions."""

    def __init__(self, cap: int, dim: int = 2):
        self.cap = cap
        self.dim = dim
        self.swarm = SwarmFields(cap, dim)
        self.grid = GridFields(cap, dim)
        self.obstacles = ObstacleFields(dim)
        self.metrics = MetricFields(cap, metric_block(cap))
        self.in_use = False
        self.owner: Any = None       # a weak reference to the engine holding it (or None)
        self._extra: dict[str, object] = {}
        self._graphs: dict[int, GraphFields] = {}    # layer graph containers by capacity
        self._graph_cap = cap

    def extra(self, name: str, make):
        """A controller's own container (``make(cap)``), allocated on first use and kept
        with the set: fields only one controller needs exist only in its runs."""
        if name not in self._extra:
            self._extra[name] = make(self.cap)
        return self._extra[name]

    def size_graph(self, n_nodes: int) -> None:
        """Choose the layer graph's container for a graph of ``n_nodes`` nodes (fewer than
        the UAVs): the set's capacity up to GRAPH_CLASSES_ABOVE slots (one container,
        compiled once per class); above, the quarter-octave class of the node count
        (2^20 UAVs in triangles: 524294 nodes in 655360 rows, not 1048576; 10^7: about
        5 * 10^6 in 5242880, not 10485760), or the smallest container the set already
        has that holds them (a reused set neither piles up containers nor compiles its
        kernels again)."""
        if self.cap <= GRAPH_CLASSES_ABOVE:
            self._graph_cap = self.cap
            return
        want = min(self.cap, quarter_octave_for(n_nodes))
        have = [c for c in self._graphs if c >= want]
        self._graph_cap = min(have) if have else want

    @property
    def graph(self) -> "GraphFields":
        """The layer graph's container (the multi-layer controller's), of the capacity
        :meth:`size_graph` chose (the set's own by default)."""
        gc = self._graph_cap
        if gc not in self._graphs:
            self._graphs[gc] = GraphFields(gc, self.dim)
        return self._graphs[gc]


def metric_block(cap: int) -> int:
    """Entries per metric block: 256 on a GPU; on the CPU about cap / 4096 (64..4096).

    Taichi's CPU backend hands a parallel loop to its threads in pieces of 512
    iterations, so a plain loop over at most 512 blocks runs on one thread, and one
    over 512-1023 blocks as two uneven pieces (the heavy block passes spread their
    blocks over the pieces, kernels/pieces.py); a few thousand blocks keep the serial
    work of each small.
    """
    if not _on_cpu():
        return 256
    return min(4096, max(64, power_of_two_for(cap) // 4096))


def _on_cpu() -> bool:
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)


class FieldPool:
    """FieldSets by capacity class, reused once released. Owned by the backend object:
    fields belong to one ``ti.init`` and die with it."""

    def __init__(self) -> None:
        self._sets: dict[tuple[int, int], list[FieldSet]] = {}

    def acquire(self, n: int, dim: int = 2, owner: Any = None) -> FieldSet:
        """A free FieldSet of capacity class ``capacity_for(n)`` in ``dim`` dimensions (new
        if none is free), held for ``owner`` (weakly: a set whose owner is gone, such as an
        engine a script dropped without releasing it, is free again)."""
        cap = capacity_for(n)
        fs = next((f for f in self._sets.setdefault((cap, dim), []) if not _held(f)), None)
        if fs is None:
            fs = FieldSet(cap, dim)
            self._sets[(cap, dim)].append(fs)
        else:
            fs.grid.folded, fs.grid.may_fold = True, False     # (a new run's builds say)
        fs.in_use = True
        fs.owner = None if owner is None else weakref.ref(owner)
        return fs

    @staticmethod
    def release(fs: FieldSet) -> None:
        fs.in_use = False
        fs.owner = None

    def in_use(self) -> int:
        """How many of the pool's FieldSets a live run holds (after a garbage collection,
        so an engine dropped in a reference cycle does not count)."""
        def count() -> int:
            return sum(_held(fs) for sets in self._sets.values() for fs in sets)
        if count() == 0:
            return 0
        import gc

        gc.collect()
        return count()


def _held(fs: FieldSet) -> bool:
    """Whether an open run holds ``fs``: acquired, not released, and its owner (if it was
    given one) still alive."""
    return fs.in_use and (fs.owner is None or fs.owner() is not None)
