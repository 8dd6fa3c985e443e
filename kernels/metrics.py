"""Metric reductions in fixed-order blocks: bitwise repeatable for any thread count.

Each block of ``BLOCK`` consecutive entries is reduced serially (float64) by one
thread into a row of partials; the driver combines the few rows in numpy.
"""

import taichi as ti

from .consensus import wrap_near
from .fastmath import sincos_f
from .forces import EMAX, ENERGY, ESUM, layer_pair, layer_pair_terms
from .histogram import BIN_OFFSET, BIN_SHIFT, hist_bin  # noqa: F401 (the bins: re-exported)
from .pieces import spread_count, spread_item

# columns of the per-UAV partials
KE, W, DMIN, NEAR, KEMAX, VX, VY, SIN, COS, ACTIVE, VDEV, YDEV, VDEV2, VZ = range(14)
N_UAV_COLS = 14
# the columns of the per-level node partials, EMAX, ESUM and ENERGY, are kernels/forces.py's


@ti.kernel
def uav_partials(sw: ti.template(), part: ti.types.ndarray(), n: ti.i32, B: ti.i32):
    """Block sums/extrema of the per-UAV metric terms (first pass) into rows 0..nb-1 of
    the host array ``part`` ((>= nb, N_UAV_COLS) float64, nb = ceil(n / B); the
    columns KE .. ACTIVE and VZ): the kinetic energy 0.5 |v|^2 of every UAV, the force
    kernel's per-UAV terms (w_obs, dmin, near), and the velocity and yaw (sin, cos)
    sums and the count of the UAVs in a subgroup."""
    for b in range((n + B - 1) // B):    # (spreading this light, streaming pass was slower)
        ke = ti.cast(0.0, ti.f64)
        w = ti.cast(0.0, ti.f64)
        dmn = ti.cast(1e300, ti.f64)
        near = ti.cast(0.0, ti.f64)
        kmax = ti.cast(0.0, ti.f64)
        vx = ti.cast(0.0, ti.f64)
        vy = ti.cast(0.0, ti.f64)
        vz = ti.cast(0.0, ti.f64)
        ss = ti.cast(0.0, ti.f64)
        cc = ti.cast(0.0, ti.f64)
        act = ti.cast(0.0, ti.f64)
        for i in range(b * B, ti.min(n, (b + 1) * B)):   # the yaws' sums in a loop of their
            if sw.sub[i] >= 0:                  # own: its polynomials overlap across UAVs
                sp, cp = sincos_f(sw.psi[i])    # (in the loop below they waited on one
                ss += ti.cast(sp, ti.f64)       # another); the block is in cache for it
                cc += ti.cast(cp, ti.f64)
        for i in range(b * B, ti.min(n, (b + 1) * B)):
            v = sw.v[i]
            k = ti.cast(0.5 * v.norm_sqr(), ti.f64)   # (the step's v: forces leave it)
            ke += k
            kmax = ti.max(kmax, k)
            w += ti.cast(sw.w_obs[i], ti.f64)
            dmn = ti.min(dmn, ti.cast(sw.dmin[i], ti.f64))
            near += ti.cast(sw.near[i], ti.f64)
            if sw.sub[i] >= 0:
                vx += ti.cast(v[0], ti.f64)
                vy += ti.cast(v[1], ti.f64)
                if ti.static(sw.dim == 3):
                    vz += ti.cast(v[2], ti.f64)
                act += 1.0
        part[b, KE] = ke
        part[b, W] = w
        part[b, DMIN] = dmn
        part[b, NEAR] = near
        part[b, KEMAX] = kmax
        part[b, VX] = vx
        part[b, VY] = vy
        part[b, VZ] = vz
        part[b, SIN] = ss
        part[b, COS] = cc
        part[b, ACTIVE] = act


@ti.kernel
def uav_deviation_partials(sw: ti.template(), mp: ti.template(), part: ti.types.ndarray(),
                           yaw_hist: ti.types.ndarray(), n: ti.i32, B: ti.i32, G: ti.i32,
                           vmx: ti.f64, vmy: ti.f64, vmz: ti.f64, mean_yaw: ti.f64):
    """The second pass, into the host arrays ``part`` (as :func:`uav_partials`; the
    columns VDEV, YDEV and VDEV2) and ``yaw_hist`` ((HIST_BINS,) int32): per block the
    largest |v - mean v| and |wrap(psi - mean yaw)| and the sum of |v - mean v|^2, and
    the histogram of the yaw deviations [deg]. The histogram is counted in one
    mp.uav_hist row per ``G`` consecutive blocks (``mp.HIST_GROUP``), each row by one
    thread, and its rows are summed into ``yaw_hist`` (integer counts: the same totals
    for any G)."""
    nb = (n + B - 1) // B
    ng = (nb + G - 1) // G
    for t in range(spread_count(ng)):        # the rows evenly over the CPU's loop pieces
        g = spread_item(t, ng)
        if g < ng:
            for q in range(yaw_hist.shape[0]):    # (its length, HIST_BINS: a run-time
                mp.uav_hist[g, q] = 0             # bound, see MetricFields.n_bins)
            for b in range(g * G, ti.min(nb, (g + 1) * G)):
                d2max = ti.cast(0.0, ti.f64)
                vdev2 = ti.cast(0.0, ti.f64)
                ydev = ti.cast(0.0, ti.f64)
                for i in range(b * B, ti.min(n, (b + 1) * B)):
                    if sw.sub[i] >= 0:
                        v = sw.v[i]
                        dx = ti.cast(v[0], ti.f64) - vmx
                        dy = ti.cast(v[1], ti.f64) - vmy
                        d2 = dx * dx + dy * dy
                        if ti.static(sw.dim == 3):
                            dz = ti.cast(v[2], ti.f64) - vmz
                            d2 += dz * dz
                        d2max = ti.max(d2max, d2)
                        vdev2 += d2
                        yd = ti.abs(wrap_near(ti.cast(sw.psi[i], ti.f64) - mean_yaw))  # (both
                        ydev = ti.max(ydev, yd)  # in [-pi, pi]: wrap's bits, without a division)
                        q = hist_bin(yd * 57.29577951308232, mp.uav_hist.shape[1])
                        mp.uav_hist[g, q] = mp.uav_hist[g, q] + 1    # row g is this thread's
                part[b, VDEV] = ti.sqrt(d2max)     # the largest |v - mean v| (sqrt is monotone)
                part[b, YDEV] = ydev
                part[b, VDEV2] = vdev2
    for q in range(yaw_hist.shape[0]):
        s = 0
        for g in range(ng):
            s += mp.uav_hist[g, q]
        yaw_hist[q] = s


@ti.kernel
def read_layer_partials(mp: ti.template(), node: ti.types.ndarray(),
                        node_hist: ti.types.ndarray(), n_blocks: ti.i32):
    """Copy the first ``n_blocks`` rows of mp.node into ``node`` ((>= n_blocks, 3)
    float64) and of mp.node_hist into ``node_hist`` ((>= n_blocks, HIST_BINS) int32);
    the driver sums each level's histogram rows (integer counts: the same totals in any
    order). A copy, not the sums: the loop that summed them compiled about 0.15 s longer."""
    for b in range(n_blocks):
        for c in ti.static(range(3)):
            node[b, c] = mp.node[b, c]
        for q in range(node_hist.shape[1]):   # (a run-time bound: see MetricFields.n_bins)
            node_hist[b, q] = mp.node_hist[b, q]


@ti.kernel
def layer_metrics(sw: ti.template(), gr: ti.template(), mp: ti.template(), first: ti.i32,
                  n_blocks: ti.i32, zeta: float, dmin: float):
    """Per block ``first:n_blocks`` of nodes (``mp.blk_lo:blk_hi`` of level
    ``blk_level``), over the sibling pairs of each node's children: max and sum of
    |D - r|, the pair energy weighted by the mean size of the two (1 for UAVs), into
    mp.node[b], and the histogram of |D - r| into mp.node_hist[b]. Children are UAVs at
    level 1 (positions x) and nodes above (centroids X of the last force pass). Where
    the force kernels gather these blocks (:func:`kernels.forces.fused_layer_metrics`),
    this kernel is not called.
    """
    nb = n_blocks - first
    for t in range(spread_count(nb)):        # the blocks evenly over the CPU's loop pieces
        b = spread_item(t, nb)
        if b < nb:
            layer_block(sw, gr, mp, first + b, zeta, dmin)


@ti.func
def layer_block(sw: ti.template(), gr: ti.template(), mp: ti.template(), b: ti.i32, zeta,
                dmin):
    """:func:`layer_metrics` of node block b, serially."""
    lev = mp.blk_level[b]
    acc = ti.Vector([0.0, 0.0, 0.0], ti.f64)      # max |D - r|, sum |D - r|, energy
    for q in range(mp.n_bins[None]):        # (a run-time bound: see MetricFields)
        mp.node_hist[b, q] = 0
    for k in range(mp.blk_lo[b], mp.blk_hi[b]):
        clo, chi = gr.clo[k], gr.chi[k]
        r = gr.r[k]
        if lev == 1:
            for a in range(clo, chi):
                for c in range(a + 1, chi):
                    acc = pair_metrics(mp, b, sw.x[a], sw.x[c], a, c, 1.0, r, zeta, dmin, acc)
        else:
            for a in range(clo, chi):
                for c in range(a + 1, chi):
                    acc = pair_metrics(mp, b, gr.X[a], gr.X[c], a, c,
                                       0.5 * (gr.size[a] + gr.size[c]), r, zeta, dmin, acc)
    mp.node[b, EMAX] = acc[0]
    mp.node[b, ESUM] = acc[1]
    mp.node[b, ENERGY] = acc[2]


@ti.func
def pair_metrics(mp: ti.template(), b: ti.i32, xa, xc, ia: ti.i32, ic: ti.i32, wgt, r, zeta,
                 dmin, acc):
    """Add one sibling pair to a block's (max, sum of |D - r|, energy) and histogram row b
    (|D - r| and the energy from :func:`kernels.forces.layer_pair`)."""
    _, err, pot = layer_pair(xa, xc, ia, ic, r, zeta, dmin)
    return layer_pair_terms(mp, b, err, pot, wgt, acc)

