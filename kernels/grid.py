"""Uniform neighbour grid: counting sort of UAV slots by cell.

Cells are squares (cubes in 3-D) whose side is at least the interaction
radius. The grid adapts to the swarm: normally it is a dense row-major grid
over the swarm's bounding box with at most ``T`` cells (coarser cells for a
sparse swarm; a query visits only the cells its disc or ball touches, at most
3 per axis, and each row of them is one contiguous range). When that would make
cells too coarse (a far outlier, a huge area) the cells are *folded* into ``T`` buckets: a cell's
row-major index over the bounding box, modulo T, so neighbouring cells of a
row stay neighbouring buckets and a query's reads stay close in memory; a
query keeps only members of the cells it wants. A folded grid's cell side
follows the occupancy the last build measured (:func:`folded_side`), not the
bounding box, so a step costs what the swarm's local density costs however
far apart its UAVs are. Memory is O(T) in both modes. The order of the
members within a bucket depends on thread timing (the count uses atomics);
gathers over neighbours therefore only use order-free reductions (integer and
fixed-point sums, min, max), so their results are the same for any thread
count. (The folded side is part of a checkpoint: it decides which groups walk
their cells once, see kernels/forces.py.)

A dense grid may be kept for several steps (:func:`grid_outdated`): built with a
``slack`` s > 0 [m], every query reaches s further than it asks, and the grid stays
valid while every UAV lies within 3/4 s of the cell it was sorted into (along each
axis), so a query still visits the cell of every UAV within its radius; the last
quarter of s is a margin for rounding. The gathers' distance tests keep the same
neighbours as a fresh grid would (which subgroups take the one-walk path of
kernels/forces.py follows the reach in cells, and with it the last bits of their
forces, see ``grid_slack`` in taichi_swarm/config/run.py). A folded grid is rebuilt
every step (its queries keep only the UAVs whose current cell they want, so a stale
bucket would hide a neighbour).

Every build records its mode on the grid's Python object (``gd.folded``, from
:func:`grid_build` and :func:`grid_from_keys`), and whether the kernels that walk it
should hold the folded walk too (``gd.may_fold``, :func:`record_mode`), a compile-time
argument of the formation kernel (the folded walk is a second copy of its pair work, a
third of its compile time), the flocking force and the Vicsek kernels. Both variants
give the same bits on a dense grid. A dense grid whose cells fill its buckets (more
than 9/10 of them: cells coarsened to the swarm's box, as at the paper's density from a
few hundred UAVs on) comes out folded at many later builds, whenever the box grows or
shifts against the cell lattice (in a whole run at n = 10^4, 8136 of 15512 builds), so
its walkers compile both walks from the start, once; a grid with buckets to spare (cells
r0 wide: the paper's 27 UAVs, a dense start) gets the dense walk alone until a build
comes out folded or full, and both from then on.
"""

import taichi as ti

from .fastmath import _single
from .levels import parallel_forms
from .limits import SCAN_CHUNK
from .pieces import spread_count, spread_item

CELL_CLAMP = 1.0e9
MAX_COARSEN = 8.0
FLAT_ROWS = 4          # a dense reach of up to this many rows is walked as one loop


@ti.func
def cell_of(p, inv_cell: float):
    c = ti.floor(p * inv_cell)
    c = ti.min(ti.max(c, -CELL_CLAMP), CELL_CLAMP)
    return ti.cast(c, ti.i32)


DENSE, FOLDED = 1, 2                      # meta[0]: the grid's mode
FULL = 4             # added to a build's mode where a dense grid's cells fill > 9/10 of T


@ti.func
def folded_bucket(cx: ti.i32, cy: ti.i32, cz: ti.i32, gm) -> ti.i32:
    """The row-major index of cell (cx, cy[, cz]) over the box from its lowest cell, modulo
    T (a power of two, so the modulo of the two's complement index is a mask, also when it
    is negative). ``gm``: :func:`grid_view`'s parameters; cz is unused in 2-D."""
    mask = ti.cast(gm[5] - 1, ti.i64)
    row = ti.cast(cy - gm[2], ti.i64)
    nx = ti.cast(gm[3], ti.i64)
    if ti.static(gm.n == 8):   # 3-D: (z, y) rows of x cells; the index modulo T from factors
        row = (row + ti.cast(cz - gm[6], ti.i64) * ti.cast(gm[4], ti.i64)) & mask  # below T,
        nx = nx & mask                                       # so no product leaves 64 bits
    idx = row * nx + ti.cast(cx - gm[1], ti.i64)
    return ti.cast(idx & mask, ti.i32)


@ti.func
def dense_row(gm, cy: ti.i32, cz: ti.i32) -> ti.i32:
    """Bucket of cell (0, cy[, cz]) of a dense grid: cell (cx, cy, cz) is this + cx."""
    row = cy - gm[2]
    if ti.static(gm.n == 8):
        row += (cz - gm[6]) * gm[4]
    return row * gm[3] - gm[1]


@ti.func
def bucket_of(gm, cc) -> ti.i32:
    """Bucket of the cell ``cc`` (a vector of cell indices) of a UAV; always in [0, T),
    also for a non-finite position."""
    cz = 0
    if ti.static(gm.n == 8):
        cz = cc[2]
    key = 0
    if gm[0] == DENSE:               # clamped to the grid's cells (the blocks in use)
        cells = gm[3] * gm[4]
        if ti.static(gm.n == 8):
            cells *= gm[7]
        key = dense_row(gm, cc[1], cz) + cc[0]
        key = ti.min(ti.max(key, 0), cells - 1)
    else:
        key = folded_bucket(cc[0], cc[1], cz, gm)
    return key


@ti.func
def grid_view(gd: ti.template()):
    """The grid's parameters as locals, read once per kernel: (gm, inv) with gm =
    (dense?, cx0, cy0, nx, ny, T) in 2-D and (dense?, cx0, cy0, nx, ny, T, cz0, nz) in
    3-D, and inv = (1 / cell side [1/m], slack [m]): the distance every query reaches
    beyond its radius (0 but for a dense grid built with a slack, see the module's
    docstring). Queries take these instead of reading the grid's fields again in every
    inner loop."""
    keys = ti.static([0, 1, 2, 3, 4, -1] + ([5, 6] if gd.dim == 3 else []))
    gm = ti.Vector([gd.meta[k] if k >= 0 else gd.T for k in ti.static(keys)])
    return gm, ti.Vector([gd.fmeta[0], gd.fmeta[2]])


@ti.func
def reach_box(gm, inv, lo, hi, radius: float):
    """Cell ranges c0..c1 (per axis) that the box ``lo..hi`` grown by ``radius`` and the
    grid's slack touches, clipped to a dense grid."""
    c0 = cell_of(lo - (radius + inv[1]), inv[0])
    c1 = cell_of(hi + (radius + inv[1]), inv[0])
    if gm[0] == 1:                            # clip to the dense grid
        if ti.static(gm.n == 8):
            c0 = ti.max(c0, ti.Vector([gm[1], gm[2], gm[6]]))
            c1 = ti.min(c1, ti.Vector([gm[1] + gm[3] - 1, gm[2] + gm[4] - 1, gm[6] + gm[7] - 1]))
        else:
            c0 = ti.max(c0, ti.Vector([gm[1], gm[2]]))
            c1 = ti.min(c1, ti.Vector([gm[1] + gm[3] - 1, gm[2] + gm[4] - 1]))
    return c0, c1


@ti.func
def reach(gm, inv, p, radius: float):
    """Cell ranges that a disc (a ball in 3-D) of ``radius`` around ``p`` touches (grown
    by the grid's slack): at most 3 cells per axis while radius + slack <= the cell side,
    2 when the side is >= 2 (radius + slack)."""
    return reach_box(gm, inv, p, p, radius)


@ti.func
def within_cells(c0, c1, extent: ti.template()) -> ti.i32:
    """Whether the reach c0..c1 spans at most ``extent`` + 1 cells along every axis."""
    ok = 1
    for d in ti.static(range(c0.n)):
        if c1[d] - c0[d] > extent:
            ok = 0
    return ok


@ti.func
def folded_segment(gd: ti.template(), gm, c0, c1, cy: ti.i32, cz: ti.i32, q: ti.i32):
    """Bucket range [lo, hi) of piece ``q`` (0 or 1) of row (``cy``[, ``cz``]) of the reach
    ``c0..c1`` in a folded grid: a row's cells are consecutive buckets that may wrap
    around T - 1."""
    lo = 0
    hi = 0
    k0 = folded_bucket(c0[0], cy, cz, gm)
    end = k0 + (c1[0] - c0[0])                 # last bucket, before wrapping
    if c1[0] - c0[0] >= gm[5] - 1:             # the row's reach covers every bucket
        if q == 0:
            lo = gd.start[0]
            hi = gd.start[gm[5]]
    elif q == 0:
        lo = gd.start[k0]
        hi = gd.start[ti.min(end, gm[5] - 1) + 1]
    elif end >= gm[5]:
        lo = gd.start[0]
        hi = gd.start[end - gm[5] + 1]
    return lo, hi


@ti.func
def in_folded_row(inv, p, c0, c1, cy: ti.i32, cz: ti.i32) -> ti.i32:
    """Whether ``p``, found in a bucket of row (``cy``[, ``cz``]) of the reach ``c0..c1``
    of a folded grid, really lies in that row's cells (other cells share the buckets)."""
    cp = cell_of(p, inv[0])
    ok = cp[1] == cy and cp[0] >= c0[0] and cp[0] <= c1[0]
    if ti.static(p.n == 3):
        ok = ok and cp[2] == cz
    return ti.cast(ok, ti.i32)


FOLDED_OCCUPANCY = 1.0    # the folded grid's target: other UAVs in a UAV's cell, on average


@ti.func
def folded_side(gd: ti.template(), n: ti.i32, sq, min_cell: float) -> float:
    """The cell side a folded grid takes at the next build, from this build's occupancy
    (``sq`` = sum of squared bucket counts): the side at which a UAV shares its cell
    with FOLDED_OCCUPANCY others on average, at the density its neighbourhood has now
    (the swarm's bounding box says nothing about it once UAVs are far apart); doubled
    when no UAV shares a bucket; within [min_cell, MAX_COARSEN min_cell]. Every query
    finds the same neighbours in any grid; the side decides the speed, and which
    subgroups take the one-walk path of kernels/forces.py (the same sums, in the same
    order)."""
    side = 1.0 / gd.fmeta[0]
    others = ti.cast(sq, float) / ti.max(n, 1) - 1.0       # others in a UAV's bucket
    if gd.meta[0] == FOLDED:
        others -= ti.cast(n, float) / gd.T                 # strangers sharing the bucket
    new = side * 2.0
    if others > 0.05:
        if ti.static(gd.dim == 3):
            new = side * ti.pow(FOLDED_OCCUPANCY / others, 1.0 / 3.0)
        else:
            new = side * ti.sqrt(FOLDED_OCCUPANCY / others)
    return ti.min(ti.max(new, min_cell), MAX_COARSEN * min_cell)


@ti.func
def scan_totals(gd: ti.template(), sums: ti.template(), sqs: ti.template(), k: ti.i32, n: ti.i32,
                min_cell: float):
    """Serially: ``sums[0:k]`` into their exclusive prefix sums, the total into
    ``start[T]`` and into the start of the first bucket block not in use, and the next
    folded side from the total of ``sqs[0:k]`` (the squared bucket counts) into
    ``fmeta[1]``."""
    acc = 0
    sq = ti.cast(0, ti.i64)
    for b in range(k):
        t = sums[b]
        sums[b] = acc
        acc += t
        sq += sqs[b]
    gd.start[gd.T] = acc
    gd.start[gd.meta[7] * gd.BLOCK] = acc      # the end of the bucket blocks in use
    gd.fmeta[1] = folded_side(gd, n, sq, min_cell)


@ti.func
def box_combine(bx, q):
    """The bounding box (lo, hi: 2 D entries) of the boxes bx and q."""
    D = ti.static(bx.n // 2)
    for d in ti.static(range(D)):
        bx[d] = ti.min(bx[d], q[d])
        bx[D + d] = ti.max(bx[D + d], q[D + d])
    return bx


@ti.func
def box_part(bx, lo: ti.template()):
    """Corner ``lo`` (True) or hi of a box (lo, hi) as a vector."""
    D = ti.static(bx.n // 2)
    off = ti.static(0 if lo else D)
    return ti.Vector([bx[off + d] for d in ti.static(range(D))])


def grid_build(sw, gd, n: int, min_cell: float, slack: float) -> None:
    """Sort UAV slots 0..n-1 into cells (:func:`build_cells`) and record the grid's mode
    on ``gd`` (:func:`record_mode`)."""
    record_mode(gd, build_cells(sw, gd, n, min_cell, slack))


def record_mode(gd, code: int) -> None:
    """Record what a build returned (``DENSE`` or ``FOLDED``, plus ``FULL`` for a dense
    grid whose cells fill more than 9/10 of its buckets) on ``gd``: ``gd.folded``, whether
    this grid is folded, and ``gd.may_fold``, whether the kernels that walk it compile the
    folded walk too (see the module's docstring and :func:`gather`): after a build that
    came out folded or full, for as long as the run holds the fields (a FieldSet taken
    from the pool starts afresh, so does a resumed run). The choice changes what
    compiles, never a result."""
    gd.folded = code & ~FULL != DENSE
    gd.may_fold = gd.may_fold or gd.folded or code & FULL != 0


@ti.kernel
def build_cells(sw: ti.template(), gd: ti.template(), n: ti.i32, min_cell: float,
                slack: float) -> ti.i32:
    """:func:`grid_build`'s kernel; returns the grid's mode (DENSE or FOLDED), plus FULL
    where a dense grid's cells fill more than 9/10 of its buckets. Afterwards
    bucket b holds ``sorted[start[b]:start[b+1]]`` (in no particular order).

    The cell side is ``max(min_cell, (box volume / TD)^(1/D))`` (D = 2 or 3; TD the
    capacity class's buckets, <= T) for a dense grid over the swarm's bounding box, whose
    passes then cover only the bucket blocks its cells use (``meta[7]``); if that would
    exceed ``MAX_COARSEN * min_cell`` (a very sparse swarm or a far outlier) the grid is
    folded, with the side :func:`folded_side` chose at the previous build (``fmeta[1]``;
    ``min_cell`` at the first). ``fmeta[0]`` is 1 / side. ``slack`` [m] >= 0: the most
    a dense grid's queries reach beyond their radius, taken as far as its cells have
    room (side - min_cell, so a query of radius min_cell still spans at most 3 cells per
    axis); the grid can then be kept while the UAVs move (:func:`grid_outdated`).
    ``fmeta[2]`` is the slack in force (0 for a folded grid, and for cells of side
    min_cell: then the grid is built every step). The cells and the mode do not depend
    on the slack.
    """
    D = ti.static(gd.dim)
    T = gd.T
    B = gd.BLOCK
    nb = T // B
    nbn = (n + B - 1) // B
    for b in range(nbn):                      # bounding box, block partials (no atomics)
        lo = ti.Vector([1e30 for _ in ti.static(range(D))])
        hi = ti.Vector([-1e30 for _ in ti.static(range(D))])
        for j in range(b * B, ti.min(n, (b + 1) * B)):
            p = sw.x[j]
            lo = ti.min(lo, p)
            hi = ti.max(hi, p)
        gd.box[b] = ti.Vector([lo[d] for d in ti.static(range(D))]
                              + [hi[d] for d in ti.static(range(D))])
    if ti.static(parallel_forms()):          # combine the blocks with min / max atomics
        for _ in range(1):
            gd.gbox[None] = gd.box[0]
        for b in range(1, nbn):
            q = gd.box[b]
            for d in ti.static(range(D)):
                ti.atomic_min(gd.gbox[None][d], q[d])
                ti.atomic_max(gd.gbox[None][D + d], q[D + d])
    ti.loop_config(serialize=True)
    for _ in range(1):
        bx = gd.box[0]
        if ti.static(parallel_forms()):
            bx = gd.gbox[None]
        else:
            for b in range(1, nbn):
                bx = box_combine(bx, gd.box[b])
        blo = box_part(bx, True)
        bhi = box_part(bx, False)
        ext = ti.max(bhi - blo, 0.0)
        side = 0.0
        TD = ti.static(gd.TD)         # the cells a dense grid aims at (<= T)
        if ti.static(D == 2):
            side = ti.max(min_cell, ti.sqrt(ext[0] * ext[1] / TD) * 1.01)
        else:         # in 3-D the partial cells at the box's faces matter: grow the side
            side = ti.max(min_cell, ti.pow(ext[0] * ext[1] * ext[2] / TD, 1.0 / 3.0) * 1.01)
            for _it in range(4):                     # until the cells (at most) fit in TD
                cells = (ext[0] / side + 2.0) * (ext[1] / side + 2.0) * (ext[2] / side + 2.0)
                if cells > TD:
                    side *= ti.pow(cells / TD, 1.0 / 3.0)
        side = ti.max(side, (ext.max() + min_cell) / (T // 2))
        gd.meta[0] = FOLDED
        gd.meta[7] = nb                  # bucket blocks in use: all of a folded grid's
        inv = 1.0 / min_cell
        gd.fmeta[2] = 0.0
        if side <= MAX_COARSEN * min_cell:
            inv = 1.0 / side
            sl = ti.min(slack, ti.max(side - min_cell, 0.0))
            c0 = cell_of(blo, inv)
            c1 = cell_of(bhi, inv)
            cells = ti.cast(1, ti.i64)
            for d in ti.static(range(D)):
                cells *= ti.cast(c1[d], ti.i64) - c0[d] + 1
            if cells <= T:
                gd.meta[0] = DENSE
                gd.fmeta[2] = sl
                gd.meta[7] = ti.cast((cells + B - 1) // B, ti.i32)   # a dense grid's cells
                gd.meta[1] = c0[0]
                gd.meta[2] = c0[1]
                gd.meta[3] = c1[0] - c0[0] + 1
                gd.meta[4] = c1[1] - c0[1] + 1
                if ti.static(D == 3):
                    gd.meta[5] = c0[2]
                    gd.meta[6] = c1[2] - c0[2] + 1
        if gd.meta[0] == FOLDED:     # cells of the side the last build's occupancy asks
            fs = ti.min(ti.max(gd.fmeta[1], min_cell), MAX_COARSEN * min_cell)  # for (cell
            inv = 1.0 / fs                                   # indices are clamped to
            c0 = cell_of(blo, inv)                           # +-CELL_CLAMP, so the
            c1 = cell_of(bhi, inv)                           # extents fit in 32 bits)
            gd.meta[1] = c0[0]
            gd.meta[2] = c0[1]
            gd.meta[3] = c1[0] - c0[0] + 1
            gd.meta[4] = c1[1] - c0[1] + 1
            if ti.static(D == 3):
                gd.meta[5] = c0[2]
                gd.meta[6] = c1[2] - c0[2] + 1
        gd.fmeta[0] = inv
    nbu = gd.meta[7]                          # the passes below cover the blocks in use
    for c in range(nbu * B):
        gd.count[c] = 0
    for t in range(spread_count(nbn)):        # in blocks: the grid's parameters read once
        b = spread_item(t, nbn)               # per block, not per UAV (the blocks spread
        if b < nbn:                           # evenly over the CPU's loop pieces)
            gm, inv = grid_view(gd)
            for i in range(b * B, ti.min(n, (b + 1) * B)):
                key = bucket_of(gm, cell_of(sw.x[i], inv[0]))
                gd.key[i] = key
                gd.slot[i] = ti.atomic_add(gd.count[key], 1)
    sort_by_key(gd, n, min_cell)
    return gd.meta[0] + full_flag(gd)


@ti.func
def full_flag(gd: ti.template()) -> ti.i32:
    """FULL where the grid is dense and its cells fill more than 9/10 of its buckets, else 0."""
    cells = ti.cast(gd.meta[3], ti.i64) * gd.meta[4]
    if ti.static(gd.dim == 3):
        cells *= gd.meta[6]
    return ti.select(gd.meta[0] == DENSE and cells * 10 > ti.cast(gd.T, ti.i64) * 9, FULL, 0)


@ti.func
def sort_by_key(gd: ti.template(), n: ti.i32, min_cell: float):
    """The rest of a build, from the bucket counts, ``key`` and ``slot`` of the slots
    0..n-1: the per-block sums, their scan, ``start`` and ``sorted`` (called at a kernel's
    top level: its loops are the kernel's)."""
    B = gd.BLOCK
    nbu = gd.meta[7]
    for b in range(nbu):
        s = 0
        s2 = ti.cast(0, ti.i64)
        for j in range(B):
            c = gd.count[b * B + j]
            s += c
            s2 += ti.cast(c, ti.i64) * c
        gd.bsum[b] = s
        gd.bsq[b] = s2
    if ti.static(parallel_forms()):          # the exclusive scan in chunks of SCAN_CHUNK
        nch = (nbu + SCAN_CHUNK - 1) // SCAN_CHUNK
        for ch in range(nch):
            s = 0
            s2 = ti.cast(0, ti.i64)
            for b in range(ch * SCAN_CHUNK, ti.min(nbu, (ch + 1) * SCAN_CHUNK)):
                s += gd.bsum[b]
                s2 += gd.bsq[b]
            gd.csum[ch] = s
            gd.csq[ch] = s2
        ti.loop_config(serialize=True)
        for _ in range(1):
            scan_totals(gd, gd.csum, gd.csq, nch, n, min_cell)
        for ch in range(nch):
            acc = gd.csum[ch]
            for b in range(ch * SCAN_CHUNK, ti.min(nbu, (ch + 1) * SCAN_CHUNK)):
                t = gd.bsum[b]
                gd.bsum[b] = acc
                acc += t
    else:
        ti.loop_config(serialize=True)
        for _ in range(1):
            scan_totals(gd, gd.bsum, gd.bsq, nbu, n, min_cell)
    for b in range(nbu):
        acc = gd.bsum[b]
        for j in range(B):
            gd.start[b * B + j] = acc
            acc += gd.count[b * B + j]
    for i in range(n):
        gd.sorted[gd.start[gd.key[i]] + gd.slot[i]] = i


def grid_from_keys(gd, n: int, min_cell: float) -> None:
    """Rebuild the buckets of the slots 0..n-1 from ``key`` and the grid's parameters
    (``meta``, ``fmeta``) as a checkpoint holds them: the grid a run had kept, not one
    from the current positions (the next folded side, ``fmeta[1]``, is recomputed: set
    it afterwards); records the mode as :func:`grid_build` does."""
    record_mode(gd, cells_from_keys(gd, n, min_cell))


@ti.kernel
def cells_from_keys(gd: ti.template(), n: ti.i32, min_cell: float) -> ti.i32:
    """:func:`grid_from_keys`'s kernel; returns the grid's mode (and FULL, as
    :func:`build_cells`)."""
    for c in range(gd.meta[7] * gd.BLOCK):
        gd.count[c] = 0
    for i in range(n):
        gd.slot[i] = ti.atomic_add(gd.count[gd.key[i]], 1)
    sort_by_key(gd, n, min_cell)
    return gd.meta[0] + full_flag(gd)


@ti.kernel
def grid_outdated(sw: ti.template(), gd: ti.template(), n: ti.i32) -> ti.i32:
    """0 if the grid can serve the positions of slots 0..n-1 as they are now: a dense grid
    built with a slack s > 0, every UAV within 3/4 s of the cell it was sorted into along
    each axis (that cell among the cells 3/4 s around it, clipped to the grid's as a
    query's reach is: a UAV that left the grid's box by less is still found), and within
    2^(mantissa bits - 3) s of the origin (so the remaining s / 4 covers the rounding of
    the positions' and the queries' sums); else 1. Integer flags per block of UAVs, so
    the answer is the same for any thread count."""
    B = gd.BLOCK
    nbn = (n + B - 1) // B
    for t in range(spread_count(nbn)):        # the blocks evenly over the CPU's loop pieces
        b = spread_item(t, nbn)
        if b < nbn:
            gm, inv = grid_view(gd)
            bad = 0
            if gm[0] != DENSE or inv[1] <= 0.0:
                bad = 1
            else:       # (branch-free: 3/4 s < the side / 2, so 1 or 2 cells per axis)
                s = 0.75 * inv[1]
                far = inv[1] * ti.static(2.0 ** (20 if _single() else 49))
                lo_cell = ti.static([1, 2, 6] if gd.dim == 3 else [1, 2])  # the grid's first
                count = ti.static([3, 4, 7] if gd.dim == 3 else [3, 4])    # cells, how many
                bot = ti.Vector([gm[k] for k in ti.static(lo_cell)])
                top = ti.Vector([gm[lo_cell[d]] + gm[count[d]] - 1
                                 for d in ti.static(range(gd.dim))])
                for i in range(b * B, ti.min(n, (b + 1) * B)):
                    p = sw.x[i]
                    c0 = ti.max(cell_of(p - s, inv[0]), bot)    # clipped as reach_box
                    c1 = ti.min(cell_of(p + s, inv[0]), top)    # clips
                    ok = ti.cast(ti.abs(p).max() < far, ti.i32)
                    for d in ti.static(range(gd.dim)):      # (beyond the grid: empty)
                        ok &= ti.cast(c0[d] <= c1[d], ti.i32)
                    k = gd.key[i]
                    width = ti.cast(c1[0] - c0[0], ti.u32)
                    found = 0
                    for cy in ti.static([c0[1], c1[1]]):    # (c0 = c1 along an axis: twice)
                        for cz in ti.static([c0[2], c1[2]] if gd.dim == 3 else [0]):
                            off = k - (dense_row(gm, cy, cz) + c0[0])   # in this row?
                            found |= ti.cast(ti.cast(off, ti.u32) <= width, ti.i32)
                    bad |= 1 - (ok & found)
            gd.moved[b] = bad
    total = 0
    ti.loop_config(serialize=True)
    for b in range(nbn):
        total += gd.moved[b]
    return ti.min(total, 1)


@ti.func
def gather_rows(gd: ti.template(), x: ti.template(), gm, inv, c0, c1, cz: ti.i32,
                pair: ti.template(), ctx, acc, opts: ti.template(), flat: ti.template(),
                folded: ti.template()):
    """:func:`gather` over the rows cy = c0[1]..c1[1] of the z layer ``cz`` (0 in 2-D);
    ``flat``: at most FLAT_ROWS of them (see :func:`gather_within`); ``folded``: whether
    the grid may be folded (else its walk is not compiled, see :func:`gather`)."""
    if ti.static(folded):
        if gm[0] == DENSE:
            acc = dense_rows(gd, x, gm, c0, c1, cz, pair, ctx, acc, opts, flat)
        else:
            for cy in range(c0[1], c1[1] + 1):
                for q in range(2):
                    lo, hi = folded_segment(gd, gm, c0, c1, cy, cz, q)
                    for e in range(lo, hi):
                        j = gd.sorted[e]
                        xj = x[j]
                        if in_folded_row(inv, xj, c0, c1, cy, cz) == 1:
                            acc = pair(ctx, acc, j, xj, opts)
    else:
        acc = dense_rows(gd, x, gm, c0, c1, cz, pair, ctx, acc, opts, flat)
    return acc


@ti.func
def dense_rows(gd: ti.template(), x: ti.template(), gm, c0, c1, cz: ti.i32, pair: ti.template(),
               ctx, acc, opts: ti.template(), flat: ti.template()):
    """:func:`gather_rows` of a dense grid: each row of the reach is one bucket range, no
    stranger."""
    if c0[0] <= c1[0]:
        if ti.static(flat):     # the rows' ranges as one loop: one exit to mispredict
            if c0[1] <= c1[1]:  # (no row: nothing to read, as in the row loop)
                acc = flat_rows(gd, x, gm, c0, c1, cz, pair, ctx, acc, opts)
        else:
            for cy in range(c0[1], c1[1] + 1):
                row = dense_row(gm, cy, cz)
                for e in range(gd.start[row + c0[0]], gd.start[row + c1[0] + 1]):
                    j = gd.sorted[e]
                    acc = pair(ctx, acc, j, x[j], opts)
    return acc


@ti.func
def flat_rows(gd: ti.template(), x: ti.template(), gm, c0, c1, cz: ti.i32, pair: ti.template(),
              ctx, acc, opts: ti.template()):
    """The dense rows c0[1]..c1[1] (1 to FLAT_ROWS of them) of the z layer ``cz`` as one
    loop over their entries, row after row: candidate t of the row it falls in is entry
    ``base + t`` of that row, chosen by selects."""
    last = c1[1]
    base = [0 for _ in ti.static(range(FLAT_ROWS))]
    ends = [0 for _ in ti.static(range(FLAT_ROWS))]
    tot = 0
    for q in ti.static(range(FLAT_ROWS)):          # rows past the reach: empty
        row = dense_row(gm, ti.min(c0[1] + q, last), cz)
        lo = gd.start[row + c0[0]]
        cnt = ti.select(c0[1] + q <= last, gd.start[row + c1[0] + 1] - lo, 0)
        base[q] = lo - tot
        tot += cnt
        ends[q] = tot
    for t in range(tot):
        b = base[FLAT_ROWS - 1]
        for q in ti.static(range(FLAT_ROWS - 2, -1, -1)):
            b = ti.select(t < ends[q], base[q], b)
        j = gd.sorted[b + t]
        acc = pair(ctx, acc, j, x[j], opts)
    return acc


@ti.func
def gather(gd: ti.template(), x: ti.template(), gm, inv, c0, c1, pair: ti.template(), ctx, acc,
           opts: ti.template(), folded: ti.template()):
    """The neighbour loop: ``acc = pair(ctx, acc, j, x[j], opts)`` for every slot j whose
    position lies in the cells ``c0..c1`` (from :func:`reach` or :func:`reach_box`);
    returns acc.

    ``pair`` is a ``ti.func`` (the per-pair work: a force, a metric, a count), ``ctx``
    what it reads (a ``ti.Struct`` of the query point and parameters), ``acc`` what it
    sums (any Taichi value or struct), ``opts`` compile-time options it is handed
    unchanged (such as whether to add metric terms). Candidates come in no fixed order, so ``pair``
    must accumulate order-free (integer or fixed-point sums, min, max) for results
    that do not depend on the thread count. Filtering by distance is ``pair``'s job.
    ``folded`` (compile-time): True where the grid may be folded; False where the caller
    knows it is dense (``gd.may_fold``, which :func:`grid_build` records): the folded
    walk, a second copy of ``pair``, is then not compiled (in the formation kernel it
    took a third of the compile time).
    """
    return gather_layers(gd, x, gm, inv, c0, c1, pair, ctx, acc, opts, False, folded)


@ti.func
def gather_within(gd: ti.template(), x: ti.template(), gm, inv, c0, c1, pair: ti.template(),
                  ctx, acc, opts: ti.template(), folded: ti.template()):
    """:func:`gather` for a reach of at most FLAT_ROWS cells along every axis (the caller
    checked ``within_cells(c0, c1, FLAT_ROWS - 1)``): in a dense grid the rows of each z
    layer are walked as one loop, so the short rows' loop exits, a mispredicted branch
    each, cost one per layer. The same candidates in the same order."""
    return gather_layers(gd, x, gm, inv, c0, c1, pair, ctx, acc, opts, True, folded)


@ti.func
def gather_layers(gd: ti.template(), x: ti.template(), gm, inv, c0, c1, pair: ti.template(),
                  ctx, acc, opts: ti.template(), flat: ti.template(), folded: ti.template()):
    if ti.static(gm.n == 8):        # 3-D: the (y, x) rows of every z layer of the reach
        for cz in range(c0[2], c1[2] + 1):
            acc = gather_rows(gd, x, gm, inv, c0, c1, cz, pair, ctx, acc, opts, flat, folded)
    else:
        acc = gather_rows(gd, x, gm, inv, c0, c1, 0, pair, ctx, acc, opts, flat, folded)
    return acc


@ti.func
def count_pair(ctx, acc, j, xj, opts: ti.template()):
    """:func:`gather` work of :func:`grid_neighbours`: count and fingerprint the others
    within ``ctx.radius``."""
    if j != ctx.i and (xj - ctx.xi).norm() < ctx.radius:
        acc.count += 1
        acc.idsum += ti.cast(j + 1, ti.i64) * ti.cast(j + 1, ti.i64)
    return acc


@ti.kernel
def grid_neighbours(sw: ti.template(), gd: ti.template(), n: ti.i32, radius: float,
                    count: ti.types.ndarray(), idsum: ti.types.ndarray()):
    """For tests: per UAV, the number of other UAVs within ``radius`` (<= cell size)
    found through the grid, and the sum of their (slot + 1)^2 (an order-free fingerprint)."""
    gm, inv = grid_view(gd)
    for i in range(n):
        xi = sw.x[i]
        c0, c1 = reach(gm, inv, xi, radius)
        acc = gather(gd, sw.x, gm, inv, c0, c1, count_pair,
                     ti.Struct(i=i, xi=xi, radius=radius),
                     ti.Struct(count=0, idsum=ti.cast(0, ti.i64)), None, True)
        count[i] = acc.count
        idsum[i] = acc.idsum


@ti.func
def visit_pair(ctx, acc, j, xj, opts: ti.template()):
    """:func:`gather` work of :func:`grid_candidates`: count every candidate."""
    return acc + 1


@ti.kernel
def grid_candidates(sw: ti.template(), gd: ti.template(), n: ti.i32, radius: float,
                    count: ti.types.ndarray()):
    """For tests and benchmarks: per UAV, the candidates a query of ``radius`` visits
    (the work of a neighbour sum: every UAV of its cells, itself included)."""
    gm, inv = grid_view(gd)
    for i in range(n):
        c0, c1 = reach(gm, inv, sw.x[i], radius)
        count[i] = gather(gd, sw.x, gm, inv, c0, c1, visit_pair, None, 0, None, True)


def kept_grid_problem(arrays, n: int, dim: int, cap: int, min_cell: float):
    """What is wrong with a kept grid's saved state (``Engine.grid_state``'s arrays
    ``grid_meta`` (8,) int, ``grid_fmeta`` (3,) float, ``grid_key`` (n,) int, in a
    mapping such as a checkpoint's) for n UAVs in ``dim`` dimensions of capacity ``cap``
    and cell side at least ``min_cell`` [m], or None: a dense grid with a slack, its
    cells within the buckets in use, every key a cell of it. (Python, not a kernel: run
    before anything is restored.)"""
    import numpy as np

    from .fields import GridFields
    from .limits import power_of_two_for

    missing = [k for k in ("grid_key", "grid_meta", "grid_fmeta") if k not in arrays]
    if missing:
        return f"missing {', '.join(missing)}"
    meta, fmeta, key = (np.asarray(arrays[k]) for k in ("grid_meta", "grid_fmeta", "grid_key"))
    if (meta.shape != (8,) or fmeta.shape != (3,) or key.shape != (n,)
            or not np.issubdtype(meta.dtype, np.integer) or not np.issubdtype(key.dtype, np.integer)
            or not np.issubdtype(fmeta.dtype, np.floating) or not np.all(np.isfinite(fmeta))):
        return "shapes or types"
    m = [int(v) for v in meta]
    T, B = GridFields.BUCKETS_PER_UAV * power_of_two_for(cap), GridFields.BLOCK
    inv, folded_side, slack = (float(v) for v in fmeta)
    counts = [m[3], m[4]] + ([m[6]] if dim == 3 else [])
    cells = 1
    for c in counts:
        cells *= c
    if m[0] != DENSE or min(counts) < 1 or cells > T or m[7] != -(-cells // B):
        return "not a dense grid of its buckets"
    if max(abs(m[1]), abs(m[2]), abs(m[5])) > CELL_CLAMP:
        return "cells beyond the clamp"
    if not (inv > 0 and 0 < slack <= 1.0 / inv - min_cell * (1 - 1e-6) and folded_side >= 0):
        return "cell side or slack"
    if n and not (0 <= int(key.min()) and int(key.max()) < cells):
        return "a key beyond its cells"
    return None
