"""The multi-layer controller's formation kernels: centroids and layer forces.

Layer forces (docs/model.md section 3) act between siblings of every level of
the layer graph; the collision avoidance they are fused with lives in
:mod:`.collision`, the neighbour loop in :mod:`.grid`. Every kernel is a
gather: each thread writes only the entries it owns, and sums run in a fixed
order, so results are bitwise repeatable for any thread count.
"""


import taichi as ti

from .collision import (avoid_acc, avoid_pair, avoid_term, finish_uav, pair_dir, params,
                        sibling_metrics)
from .grid import FLAT_ROWS, gather, gather_within, grid_view, reach, reach_box, within_cells
from .histogram import hist_bin
from .levels import parallel_forms
from .pieces import spread_count, spread_item


@ti.func
def layer_pair(Xa, Xb, ia: ti.i32, ib: ti.i32, r: float, zeta: float, dmin: float):
    """Layer potential between siblings a and b (docs/model.md section 3).

    Returns (force on a (a vector of 2 or 3), |D - r|, V(D) = zeta (D ln(D/r) - D + r)),
    with D clamped to >= dmin.
    """
    diff = Xb - Xa
    dist = diff.norm()
    u = pair_dir(diff, dist, ia, ib)
    dc = ti.max(dist, dmin)
    lg = ti.log(dc / r)
    return zeta * lg * u, ti.abs(dist - r), zeta * (dc * lg - dc + r)


EMAX, ESUM, ENERGY = range(3)       # the columns of a layer-metric block (MetricFields.node)


@ti.func
def layer_pair_terms(mp: ti.template(), b: ti.i32, err, pot, wgt, acc):
    """Add one sibling pair (``err`` = |D - r|, ``pot`` = its energy, both from
    :func:`layer_pair`; ``wgt`` its weight) to a layer-metric block's (max, sum of
    |D - r|, energy) ``acc`` (float64) and to histogram row b; returns acc."""
    e64 = ti.cast(err, ti.f64)
    q = hist_bin(err, mp.node_hist.shape[1])
    mp.node_hist[b, q] = mp.node_hist[b, q] + 1       # row b is this thread's: no atomic
    return ti.Vector([ti.max(acc[0], e64), acc[1] + e64, acc[2] + ti.cast(wgt * pot, ti.f64)],
                     ti.f64)


@ti.func
def pair_sink(mp: ti.template(), b: ti.i32, err, pot, lacc, fused: ti.template()):
    """:func:`layer_pair_terms` of a level-1 pair (weight 1) when the formation kernel
    gathers the layer metrics (``fused``); else lacc unchanged."""
    if ti.static(fused):
        lacc = layer_pair_terms(mp, b, err, pot, 1.0, lacc)
    return lacc


def fused_layer_metrics() -> bool:
    """Whether the force kernels' metric passes gather the layer metrics (one thread per
    node block, in the order of :func:`kernels.metrics.layer_metrics`): the formation
    kernel level 1's, :func:`upper_layer_forces` those of the levels above; on the CPU.
    The parallel forms (a GPU) keep a thread per node and leave them to layer_metrics."""
    return not parallel_forms()


@ti.kernel
def centroids_level1(sw: ti.template(), gr: ti.template(), n_sub: ti.i32):
    """Centroid ``gr.X`` of every subgroup from its UAVs."""
    for k in range(n_sub):
        acc = ti.Vector.zero(float, sw.dim)
        for i in range(gr.clo[k], gr.chi[k]):
            acc += sw.x[i]
        gr.X[k] = acc / gr.size[k]


@ti.kernel
def upper_layer_forces(gr: ti.template(), mp: ti.template(), lo: ti.i32, hi: ti.i32,
                       zeta: float, dmin: float, first: ti.i32, n_blocks: ti.i32,
                       with_metrics: ti.template(), triangles: ti.template(),
                       fours: ti.template()):
    """Layer-m force (m >= 2) on every child of the groups ``lo:hi``, into ``gr.F``.

    Groups of three (``triangles``) and four (``fours``) have paths in registers, each
    compiled only where the controller finds such groups common
    (``controllers/multilayer.formation_paths``); others, and these where their path is
    not compiled, take the general loop (the same sums in the same order).

    ``with_metrics`` (on the CPU, :func:`fused_layer_metrics`): the layer metrics of
    these levels too, from the same :func:`layer_pair` values, one thread per node
    block ``first:n_blocks`` (the blocks of levels 2..L, which cover ``lo:hi``) in the
    order of :func:`kernels.metrics.layer_metrics`, so both give the same bytes."""
    if ti.static(with_metrics):
        nb = n_blocks - first
        for t in range(spread_count(nb)):    # the blocks evenly over the CPU's loop pieces
            blk = first + spread_item(t, nb)
            if blk < n_blocks:
                for q in range(mp.n_bins[None]):     # (a run-time bound: see MetricFields)
                    mp.node_hist[blk, q] = 0
                acc = ti.Vector([0.0, 0.0, 0.0], ti.f64)  # max |D - r|, sum |D - r|, energy
                for k in range(mp.blk_lo[blk], mp.blk_hi[blk]):
                    acc = parent_forces(gr, mp, k, zeta, dmin, blk, acc, True, triangles,
                                        fours)
                mp.node[blk, EMAX] = acc[0]
                mp.node[blk, ESUM] = acc[1]
                mp.node[blk, ENERGY] = acc[2]
    else:
        for k in range(lo, hi):
            parent_forces(gr, mp, k, zeta, dmin, 0, ti.Vector([0.0, 0.0, 0.0], ti.f64), False,
                          triangles, fours)


@ti.func
def upper_pair(gr: ti.template(), mp: ti.template(), xa, xb, a: ti.i32, b: ti.i32, r: float,
               zeta: float, dmin: float, blk: ti.i32, acc, with_metrics: ti.template()):
    """:func:`layer_pair` of the children a, b of a node above level 1; with metrics,
    also into block ``blk``'s layer metrics (the energy weighted by the mean size of the
    two, as :func:`kernels.metrics.layer_block` weighs it). Returns (force on a, acc)."""
    f, err, pot = layer_pair(xa, xb, a, b, r, zeta, dmin)
    if ti.static(with_metrics):
        acc = layer_pair_terms(mp, blk, err, pot, 0.5 * (gr.size[a] + gr.size[b]), acc)
    return f, acc


@ti.func
def parent_forces(gr: ti.template(), mp: ti.template(), k: ti.i32, zeta: float, dmin: float,
                  blk: ti.i32, acc, with_metrics: ti.template(), triangles: ti.template(),
                  fours: ti.template()):
    """:func:`upper_layer_forces` of node k's children; returns acc (see
    :func:`upper_pair`)."""
    clo, chi = gr.clo[k], gr.chi[k]
    r = gr.r[k]
    done = 0
    if ti.static(triangles):             # (compiled where groups of three are common)
        if chi - clo == 3:               # all in registers
            done = 1
            a, b, c = clo, clo + 1, clo + 2
            xa, xb, xc = gr.X[a], gr.X[b], gr.X[c]
            fab, acc = upper_pair(gr, mp, xa, xb, a, b, r, zeta, dmin, blk, acc, with_metrics)
            fac, acc = upper_pair(gr, mp, xa, xc, a, c, r, zeta, dmin, blk, acc, with_metrics)
            fbc, acc = upper_pair(gr, mp, xb, xc, b, c, r, zeta, dmin, blk, acc, with_metrics)
            gr.F[a] = fab + fac
            gr.F[b] = fbc - fab
            gr.F[c] = -fac - fbc
    if ti.static(fours):                 # (compiled where groups of four are common)
        if chi - clo == 4:               # all in registers, the sums of the loop
            done = 1                     # below in its order
            a, b, c, d = clo, clo + 1, clo + 2, clo + 3
            xa, xb, xc, xd = gr.X[a], gr.X[b], gr.X[c], gr.X[d]
            fab, acc = upper_pair(gr, mp, xa, xb, a, b, r, zeta, dmin, blk, acc, with_metrics)
            fac, acc = upper_pair(gr, mp, xa, xc, a, c, r, zeta, dmin, blk, acc, with_metrics)
            fad, acc = upper_pair(gr, mp, xa, xd, a, d, r, zeta, dmin, blk, acc, with_metrics)
            fbc, acc = upper_pair(gr, mp, xb, xc, b, c, r, zeta, dmin, blk, acc, with_metrics)
            fbd, acc = upper_pair(gr, mp, xb, xd, b, d, r, zeta, dmin, blk, acc, with_metrics)
            fcd, acc = upper_pair(gr, mp, xc, xd, c, d, r, zeta, dmin, blk, acc, with_metrics)
            gr.F[a] = fab + fac + fad
            gr.F[b] = -fab + (fbc + fbd)
            gr.F[c] = (-fac - fbc) + fcd
            gr.F[d] = -fad - fbd - fcd
    if done == 0:
        for q in range(clo, chi):
            gr.F[q] = ti.Vector.zero(float, gr.dim)
        for a in range(clo, chi):
            xa = gr.X[a]
            fa = ti.Vector.zero(float, gr.dim)
            for b in range(a + 1, chi):
                f, acc = upper_pair(gr, mp, xa, gr.X[b], a, b, r, zeta, dmin, blk, acc,
                                    with_metrics)
                fa += f
                gr.F[b] -= f
            gr.F[a] += fa
    return acc


@ti.func
def nearest_outside(j: ti.i32, lo: ti.i32, size, nearest, r0sq):
    """``nearest`` (a squared distance) for a candidate j outside the group lo:lo+size,
    r0sq (never within reach) for a member. A select, not a branch: a third of a compact
    group's candidates are its own members, in no predictable order, and a mispredicted
    branch per candidate cost a quarter of the formation kernel."""
    is_member = ti.cast(j - lo, ti.u32) < ti.cast(size, ti.u32)
    return ti.select(is_member, r0sq, nearest)


COMPACT_MAX = 5       # groups of up to this many UAVs have a compact path (one cell walk)
COMPACT_EXTENT = 3    # ... when their reach spans at most COMPACT_EXTENT + 1 cells per axis
assert COMPACT_EXTENT < FLAT_ROWS     # so their walk is gather_within's (kernels/grid.py)
FAR = 1.0e18          # where the unused member slots of the compact and chunked paths sit
                      # (never within r0)


def group_pair_of(slots: int):
    """The :func:`kernels.grid.gather` work of a compact path with ``slots`` (2 to
    COMPACT_MAX) member slots: for the UAVs ``ctx.lo .. ctx.hi - 1`` of a compact
    subgroup at once; unused member slots sit at FAR (siblings skipped: their pairs are
    counted separately). Fewer slots keep the accumulators of a metric step in registers."""

    @ti.func
    def group_pair(ctx, acc, j, xj, with_metrics: ti.template()):
        lo, hi = ctx.lo, ctx.hi
        d0, d1 = xj - ctx.x0, xj - ctx.x1
        d2, d3, d4 = d0, d0, d0
        s0, s1 = d0.norm_sqr(), d1.norm_sqr()
        s2, s3, s4 = s0, s0, s0
        nearest = ti.min(s0, s1)
        if ti.static(slots >= 3):
            d2 = xj - ctx.x2
            s2 = d2.norm_sqr()
            nearest = ti.min(nearest, s2)
        if ti.static(slots >= 4):
            d3 = xj - ctx.x3
            s3 = d3.norm_sqr()
        if ti.static(slots >= 5):
            d4 = xj - ctx.x4
            s4 = d4.norm_sqr()
            nearest = ti.min(ti.min(s0, s1), ti.min(s2, ti.min(s3, s4)))
        elif ti.static(slots == 4):
            nearest = ti.min(ti.min(s0, s1), ti.min(s2, s3))
        if nearest_outside(j, lo, hi - lo, nearest, ctx.c.r0sq) < ctx.c.r0sq:
            acc.a0 = avoid_term(ctx.c, acc.a0, lo, j, d0, s0, lo, hi, with_metrics)
            acc.a1 = avoid_term(ctx.c, acc.a1, lo + 1, j, d1, s1, lo, hi, with_metrics)
            if ti.static(slots >= 3):
                acc.a2 = avoid_term(ctx.c, acc.a2, lo + 2, j, d2, s2, lo, hi, with_metrics)
            if ti.static(slots >= 4):
                acc.a3 = avoid_term(ctx.c, acc.a3, lo + 3, j, d3, s3, lo, hi, with_metrics)
            if ti.static(slots >= 5):
                acc.a4 = avoid_term(ctx.c, acc.a4, lo + 4, j, d4, s4, lo, hi, with_metrics)
        return acc

    return group_pair


GROUP_PAIR = {s: group_pair_of(s) for s in range(2, COMPACT_MAX + 1)}


@ti.func
def member(sw: ti.template(), lo: ti.i32, hi: ti.i32, q: ti.template()):
    """Position of member q of the group lo:hi, FAR beyond its size."""
    x = ti.Vector([FAR for _ in ti.static(range(sw.dim))])
    if lo + q < hi:
        x = sw.x[lo + q]
    return x


@ti.func
def compact_group(sw: ti.template(), od: ti.template(), gd: ti.template(), gm, inv, lo: ti.i32,
                  hi: ti.i32, r: float, zeta: float, fup, c, with_metrics: ti.template(),
                  mp: ti.template(), blk: ti.i32, lacc, fused: ti.template(),
                  slots: ti.template(), folded: ti.template()):
    """The forces of a group of 2..``slots`` UAVs (slots <= COMPACT_MAX) whose members
    lie within a few cells: layer-1 forces among them in registers (each pair once), one
    cell walk for all of them. Returns (0, lacc) (and does nothing) when the group is not
    compact, else (1, lacc with the group's pairs, see :func:`pair_sink`)."""
    xm = [member(sw, lo, hi, q) for q in ti.static(range(slots))]
    xs = xm + [xm[0] for _ in ti.static(range(COMPACT_MAX - slots))]   # unread by the walk
    bl = sw.x[lo]
    bh = sw.x[lo]
    for q in ti.static(range(1, slots)):
        if lo + q < hi:
            bl = ti.min(bl, xm[q])
            bh = ti.max(bh, xm[q])
    c0, c1 = reach_box(gm, inv, bl, bh, c.r0)
    done = 0
    if within_cells(c0, c1, COMPACT_EXTENT) == 1:
        done = 1
        fl = [ti.Vector.zero(float, sw.dim) for _ in ti.static(range(slots))]
        for a in ti.static(range(slots)):            # in the order of the per-member path,
            fa = ti.Vector.zero(float, sw.dim)       # so both give the same bits
            for b in ti.static(range(a + 1, slots)):
                if lo + b < hi:
                    f, err, pot = layer_pair(xm[a], xm[b], lo + a, lo + b, r, zeta, c.dmin)
                    lacc = pair_sink(mp, blk, err, pot, lacc, fused)
                    fa += f
                    fl[b] -= f
            fl[a] += fa
        acc = gather_within(gd, sw.x, gm, inv, c0, c1, GROUP_PAIR[slots],
                     ti.Struct(c=c, lo=lo, hi=hi, x0=xs[0], x1=xs[1], x2=xs[2], x3=xs[3],
                               x4=xs[4]),
                     ti.Struct(a0=avoid_acc(c, sw.dim), a1=avoid_acc(c, sw.dim),
                               a2=avoid_acc(c, sw.dim), a3=avoid_acc(c, sw.dim),
                               a4=avoid_acc(c, sw.dim)), with_metrics, folded)
        accs = [acc.a0, acc.a1, acc.a2, acc.a3, acc.a4]
        if ti.static(with_metrics):     # sibling pairs count for min_dist, near misses
            for a in ti.static(range(slots)):
                for b in ti.static(range(a + 1, slots)):
                    if lo + b < hi:
                        accs[a].dmn, accs[b].dmn, accs[a].near = sibling_metrics(
                            xm[a], xm[b], c, accs[a].dmn, accs[b].dmn, accs[a].near)
        for q in ti.static(range(slots)):
            if lo + q < hi:
                finish_uav(sw, od, lo + q, fl[q] + fup, accs[q], c, with_metrics)
    return done, lacc


CHUNK = 3             # members per walk of the chunked path of larger groups (its three
                      # member slots are written out: x0..x2, a, b, d)


@ti.func
def chunk_pair(ctx, acc, j, xj, with_metrics: ti.template()):
    """:func:`kernels.grid.gather` work for the members ``ctx.mb .. ctx.mb + 2`` (CHUNK
    of them; slots past the group sit at FAR) of the group ``ctx.lo:ctx.hi`` at once
    (the group's members skipped: their pairs are counted separately): a chunk of the
    chunked path, or a whole compact triangle (mb = lo, hi = lo + 3)."""
    mb = ctx.mb
    d0 = xj - ctx.x0
    d1 = xj - ctx.x1
    d2 = xj - ctx.x2
    s0 = d0.norm_sqr()
    s1 = d1.norm_sqr()
    s2 = d2.norm_sqr()
    nearest = ti.min(s0, ti.min(s1, s2))
    if nearest_outside(j, ctx.lo, ctx.hi - ctx.lo, nearest, ctx.c.r0sq) < ctx.c.r0sq:
        acc.a = avoid_term(ctx.c, acc.a, mb, j, d0, s0, ctx.lo, ctx.hi, with_metrics)
        acc.b = avoid_term(ctx.c, acc.b, mb + 1, j, d1, s1, ctx.lo, ctx.hi, with_metrics)
        acc.d = avoid_term(ctx.c, acc.d, mb + 2, j, d2, s2, ctx.lo, ctx.hi, with_metrics)
    return acc


@ti.func
def chunk_reach(sw: ti.template(), gm, inv, mb: ti.i32, hi: ti.i32, r0: float):
    """The members mb.. mb + CHUNK - 1 of a group ending at hi (FAR past it) and the cell
    range their box grown by r0 touches: (x0, x1, x2, c0, c1)."""
    x0 = sw.x[mb]
    x1 = member(sw, mb, hi, 1)
    x2 = member(sw, mb, hi, 2)
    bl = x0
    bh = x0
    if mb + 1 < hi:
        bl = ti.min(bl, x1)
        bh = ti.max(bh, x1)
    if mb + 2 < hi:
        bl = ti.min(bl, x2)
        bh = ti.max(bh, x2)
    c0, c1 = reach_box(gm, inv, bl, bh, r0)
    return x0, x1, x2, c0, c1


@ti.func
def chunked_group(sw: ti.template(), od: ti.template(), gd: ti.template(), gm, inv,
                  lo: ti.i32, hi: ti.i32, r: float, zeta: float, fup, c,
                  with_metrics: ti.template(), mp: ti.template(), blk: ti.i32, lacc,
                  fused: ti.template(), folded: ti.template()):
    """The forces of a group of more than CHUNK UAVs whose members, CHUNK at a time,
    lie within a few cells: one cell walk per CHUNK members (a group of six walks
    twice, not six times); the layer-1 forces as the per-member path sums them.
    Returns (0, lacc) (and does nothing) when a chunk is not compact, else (1, lacc)."""
    ok = 1
    n_chunks = (hi - lo + CHUNK - 1) // CHUNK
    for t in range(n_chunks):
        _, _, _, c0, c1 = chunk_reach(sw, gm, inv, lo + t * CHUNK, hi, c.r0)
        if within_cells(c0, c1, COMPACT_EXTENT) == 0:
            ok = 0
    if ok == 1:
        lacc = layer1_forces(sw, lo, hi, r, zeta, c.dmin, mp, blk, lacc, fused)
        for t in range(n_chunks):
            mb = lo + t * CHUNK
            x0, x1, x2, c0, c1 = chunk_reach(sw, gm, inv, mb, hi, c.r0)
            acc = gather_within(gd, sw.x, gm, inv, c0, c1, chunk_pair,
                         ti.Struct(c=c, lo=lo, hi=hi, mb=mb, x0=x0, x1=x1, x2=x2),
                         ti.Struct(a=avoid_acc(c, sw.dim), b=avoid_acc(c, sw.dim),
                                   d=avoid_acc(c, sw.dim)), with_metrics, folded)
            accs = [acc.a, acc.b, acc.d]
            xs = [x0, x1, x2]
            for q in ti.static(range(CHUNK)):
                i = mb + q
                if i < hi:
                    if ti.static(with_metrics):  # its siblings count for min_dist, near misses
                        for b in range(lo, hi):  # (every pair once for the near misses)
                            if b != i:
                                dmn, _, near = sibling_metrics(xs[q], sw.x[b], c,
                                                               accs[q].dmn, c.r0, accs[q].near)
                                accs[q].dmn = dmn
                                if b > i:
                                    accs[q].near = near
                    finish_uav(sw, od, i, sw.f[i] + fup, accs[q], c, with_metrics)
    return ok, lacc


@ti.func
def layer1_forces(sw: ti.template(), lo: ti.i32, hi: ti.i32, r: float, zeta: float,
                  dmin: float, mp: ti.template(), blk: ti.i32, lacc, fused: ti.template()):
    """Layer-1 forces among the UAVs lo:hi, each pair once, into sw.f; returns lacc with
    their pairs (:func:`pair_sink`)."""
    for i in range(lo, hi):
        sw.f[i] = ti.Vector.zero(float, sw.dim)
    for a in range(lo, hi):
        xa = sw.x[a]
        fa = ti.Vector.zero(float, sw.dim)
        for b in range(a + 1, hi):
            f, err, pot = layer_pair(xa, sw.x[b], a, b, r, zeta, dmin)
            lacc = pair_sink(mp, blk, err, pot, lacc, fused)
            fa += f
            sw.f[b] -= f
        sw.f[a] += fa
    return lacc


@ti.func
def compact_triangle(sw: ti.template(), od: ti.template(), gd: ti.template(), gm, inv,
                     lo: ti.i32, r: float, zeta: float, r0: float, dmin: float, fup, c,
                     with_metrics: ti.template(), mp: ti.template(), blk: ti.i32, lacc,
                     fused: ti.template(), folded: ti.template()):
    """The forces of the group of three UAVs lo..lo + 2 when its members lie within a few
    cells: layer-1 forces in registers, one cell walk for the three. Returns (0, lacc)
    (and does nothing) when the triangle is not compact, else (1, lacc with its pairs,
    see :func:`pair_sink`)."""
    done = 0
    x0, x1, x2 = sw.x[lo], sw.x[lo + 1], sw.x[lo + 2]
    c0, c1 = reach_box(gm, inv, ti.min(x0, ti.min(x1, x2)), ti.max(x0, ti.max(x1, x2)),
                       r0)
    if within_cells(c0, c1, COMPACT_EXTENT) == 1:        # a compact triangle
        done = 1
        f01, e01, p01 = layer_pair(x0, x1, lo, lo + 1, r, zeta, dmin)
        f02, e02, p02 = layer_pair(x0, x2, lo, lo + 2, r, zeta, dmin)
        f12, e12, p12 = layer_pair(x1, x2, lo + 1, lo + 2, r, zeta, dmin)
        lacc = pair_sink(mp, blk, e01, p01, lacc, fused)
        lacc = pair_sink(mp, blk, e02, p02, lacc, fused)
        lacc = pair_sink(mp, blk, e12, p12, lacc, fused)
        acc = gather_within(gd, sw.x, gm, inv, c0, c1, chunk_pair,
                     ti.Struct(c=c, lo=lo, hi=lo + 3, mb=lo, x0=x0, x1=x1, x2=x2),
                     ti.Struct(a=avoid_acc(c, sw.dim), b=avoid_acc(c, sw.dim),
                               d=avoid_acc(c, sw.dim)),
                     with_metrics, folded)
        if ti.static(with_metrics):     # sibling pairs count for min_dist, near misses
            acc.a.dmn, acc.b.dmn, acc.a.near = sibling_metrics(
                x0, x1, c, acc.a.dmn, acc.b.dmn, acc.a.near)
            acc.a.dmn, acc.d.dmn, acc.a.near = sibling_metrics(
                x0, x2, c, acc.a.dmn, acc.d.dmn, acc.a.near)
            acc.b.dmn, acc.d.dmn, acc.b.near = sibling_metrics(
                x1, x2, c, acc.b.dmn, acc.d.dmn, acc.b.near)
        finish_uav(sw, od, lo, (f01 + f02) + fup, acc.a, c, with_metrics)
        finish_uav(sw, od, lo + 1, (f12 - f01) + fup, acc.b, c, with_metrics)
        finish_uav(sw, od, lo + 2, (-f02 - f12) + fup, acc.d, c, with_metrics)
    return done, lacc


@ti.kernel
def formation_forces(sw: ti.template(), gr: ti.template(), gd: ti.template(),
                     od: ti.template(), mp: ti.template(), n_sub: ti.i32, n_layers: ti.i32,
                     zeta: float, n_active: ti.i32, n_discs: ti.i32, eta: float,
                     eta_lin: float, r0: float, dmin: float, safety: float, fx: float, wx: float,
                     with_metrics: ti.template(), compact: ti.template(),
                     triangles: ti.template(), chunks: ti.template(), fused: ti.template(),
                     folded: ti.template()):
    """Formation force per UAV (no damping) into ``sw.f``; call with keyword arguments.

    Per subgroup (:func:`subgroup_forces`): the layer-1 forces among its UAVs, the layer
    forces of the levels above (``gr.Facc`` of the subgroup, already pushed
    down), the static discs, and the collision avoidance of every non-sibling
    UAV closer than r0, gathered through the grid. Two compile-time choices (the
    controller's, from the sizes of the graph's groups) give a group whose members lie
    within a few cells one walk of the cells around all of them: ``triangles`` (groups
    of three are common, N0 = 2) compiles the path of a triangle, ``compact`` >= 2
    (2..COMPACT_MAX; 0 for none) the path of the groups of 2..``compact`` UAVs (other
    than triangles where they have their own), with ``compact`` member slots (N0 = 1,
    3, 4: 2, 4, 5); a third, ``chunks`` (groups of more than COMPACT_MAX are common,
    N0 >= 5), one walk per CHUNK members for the groups of more than CHUNK that no
    other path took. Other groups walk each member's cells (the same sums in the same
    order; the compiler may fuse a multiply-add in one path and not in another, so
    the last bits can differ between paths). UAVs in no subgroup (frozen ones, slots n_active..n-1,
    or every UAV when there is no layer) are left to :func:`loose_uav_forces`.
    With metrics: per-UAV obstacle energy (each pair once),
    minimum distance to any UAV within r0 (r0 if none) and near-miss count
    (pairs once); with ``fused`` (:func:`fused_layer_metrics`, decided once by the
    caller), also the level-1 layer metrics (``mp``'s node blocks and histogram rows
    of level 1, in the order of :func:`kernels.metrics.layer_metrics`, from the same
    :func:`layer_pair` values).
    The collision parameters (n_active .. wx) are those of :func:`kernels.collision.params`.
    ``folded``: whether the grid may be folded (``gd.may_fold``, as the builds recorded
    it); False compiles the walks of a dense grid alone (:func:`kernels.grid.gather`).
    """
    if ti.static(with_metrics and fused):
        nb1 = mp.level_blk[2]                # level 1's metric blocks (subgroups blk_lo:blk_hi),
        for t in range(spread_count(nb1)):   # evenly over the CPU's loop pieces
            blk = spread_item(t, nb1)
            if blk < nb1:
                for q in range(mp.n_bins[None]):     # (a run-time bound: see MetricFields)
                    mp.node_hist[blk, q] = 0
                lacc = ti.Vector([0.0, 0.0, 0.0], ti.f64)  # max |D - r|, sum |D - r|, energy
                for k in range(mp.blk_lo[blk], mp.blk_hi[blk]):
                    lacc = subgroup_forces(sw, gr, gd, od, k, n_layers, zeta, n_active,
                                           n_discs, eta, eta_lin, r0, dmin, safety, fx, wx,
                                           with_metrics, compact, triangles, chunks, mp, blk,
                                           lacc, True, folded)
                mp.node[blk, EMAX] = lacc[0]
                mp.node[blk, ESUM] = lacc[1]
                mp.node[blk, ENERGY] = lacc[2]
    else:
        for k in range(n_sub):
            subgroup_forces(sw, gr, gd, od, k, n_layers, zeta, n_active, n_discs, eta,
                            eta_lin, r0, dmin, safety, fx, wx, with_metrics, compact,
                            triangles, chunks, mp, 0, ti.Vector([0.0, 0.0, 0.0], ti.f64), False,
                            folded)


@ti.func
def subgroup_forces(sw: ti.template(), gr: ti.template(), gd: ti.template(), od: ti.template(),
                    k: ti.i32, n_layers: ti.i32, zeta: float, n_active: ti.i32,
                    n_discs: ti.i32, eta: float, eta_lin: float, r0: float, dmin: float,
                    safety: float, fx: float, wx: float, with_metrics: ti.template(),
                    compact: ti.template(), triangles: ti.template(), chunks: ti.template(),
                    mp: ti.template(), blk: ti.i32, lacc, fused: ti.template(),
                    folded: ti.template()):
    """:func:`formation_forces` of subgroup k; returns lacc with its level-1 pairs
    (:func:`pair_sink`)."""
    gm, inv = grid_view(gd)      # per subgroup: locals the inner loops keep in registers
    c = params(n_active, n_discs, eta, eta_lin, r0, dmin, safety, fx, wx)
    lo, hi = gr.clo[k], gr.chi[k]
    r = gr.r[k]
    fup = ti.Vector.zero(float, sw.dim)
    if n_layers >= 2:
        fup = gr.Facc[k]
    done = 0
    if ti.static(triangles):
        if hi - lo == 3:
            done, lacc = compact_triangle(sw, od, gd, gm, inv, lo, r, zeta, r0, dmin, fup, c,
                                          with_metrics, mp, blk, lacc, fused, folded)
    if ti.static(compact >= 2):    # groups of 2..compact (compiled only for graphs with
        size = hi - lo                 # many of them: N0 = 1, 3, 4; triangles too where
        fits = 2 <= size and size <= compact           # they have no path of their own)
        if ti.static(triangles):       # triangles have their own path
            fits = fits and size != 3
        if fits:
            done, lacc = compact_group(sw, od, gd, gm, inv, lo, hi, r, zeta, fup, c,
                                       with_metrics, mp, blk, lacc, fused, compact, folded)
    if ti.static(chunks):          # larger groups, CHUNK members a walk (compiled for
        if done == 0 and hi - lo > CHUNK:             # graphs with many of them: N0 >= 5)
            done, lacc = chunked_group(sw, od, gd, gm, inv, lo, hi, r, zeta, fup, c,
                                       with_metrics, mp, blk, lacc, fused, folded)
    if done == 0:
        lacc = layer1_forces(sw, lo, hi, r, zeta, dmin, mp, blk, lacc, fused)
        for i in range(lo, hi):
            xi = sw.x[i]
            c0, c1 = reach(gm, inv, xi, r0)
            acc = gather(gd, sw.x, gm, inv, c0, c1, avoid_pair,
                         ti.Struct(c=c, i=i, xi=xi, slo=lo, shi=hi),
                         avoid_acc(c, sw.dim), with_metrics, folded)
            finish_uav(sw, od, i, sw.f[i] + fup, acc, c, with_metrics)
    return lacc


@ti.kernel
def loose_uav_forces(sw: ti.template(), gd: ti.template(), od: ti.template(), first: ti.i32,
                     n: ti.i32, n_active: ti.i32, n_discs: ti.i32, eta: float, eta_lin: float,
                     r0: float, dmin: float, safety: float, fx: float, wx: float,
                     with_metrics: ti.template()):
    """:func:`formation_forces` for the UAVs ``first:n`` in no subgroup (frozen ones, or
    all when the graph has no layer): collision avoidance and discs only. Its own
    kernel, so runs without such UAVs never compile it. Call with keyword arguments."""
    for i in range(first, n):
        gm, inv = grid_view(gd)
        c = params(n_active, n_discs, eta, eta_lin, r0, dmin, safety, fx, wx)
        xi = sw.x[i]
        c0, c1 = reach(gm, inv, xi, r0)
        acc = gather(gd, sw.x, gm, inv, c0, c1, avoid_pair,
                     ti.Struct(c=c, i=i, xi=xi, slo=0, shi=0), avoid_acc(c, sw.dim),
                     with_metrics, True)
        finish_uav(sw, od, i, ti.Vector.zero(float, sw.dim), acc, c, with_metrics)
