"""Metric reductions in fixed-order blocks: bitwise repeatable for any thread count.

Each block of ``BLOCK`` consecutive entries is reduced serially (float64) by one
thread into a row of partials; the driver combines the few rows in numpy.
"""

import taichi as ti

from .consensus import wrap

# columns of the per-UAV partials
KE, W, DMIN, NEAR, KEMAX, VX, VY, SIN, COS, ACTIVE, VDEV, YDEV = range(12)
N_UAV_COLS = 12
# columns of the per-level node partials
EMAX, ESUM, ENERGY = range(3)
# histograms: bin b holds values in [10^(b/8 + LOG_MIN), 10^((b+1)/8 + LOG_MIN))
BINS_PER_DECADE = 8
LOG_MIN = -12.0


@ti.func
def hist_bin(v, nbins: ti.template()) -> ti.i32:
    """Log-scale bin of a value >= 0 (values below 1e-12 go to bin 0)."""
    lv = ti.log(ti.max(ti.cast(v, ti.f32), 1e-30)) * 0.4342944819   # log10
    b = ti.cast(ti.floor((lv - LOG_MIN) * BINS_PER_DECADE), ti.i32)
    return ti.min(ti.max(b, 0), nbins - 1)


@ti.kernel
def uav_partials(sw: ti.template(), mp: ti.template(), n: ti.i32, B: ti.i32):
    """Block sums/extrema of the per-UAV metric terms (first pass)."""
    for b in range((n + B - 1) // B):
        ke = ti.cast(0.0, ti.f64)
        w = ti.cast(0.0, ti.f64)
        dmn = ti.cast(1e300, ti.f64)
        near = ti.cast(0.0, ti.f64)
        kmax = ti.cast(0.0, ti.f64)
        vx = ti.cast(0.0, ti.f64)
        vy = ti.cast(0.0, ti.f64)
        ss = ti.cast(0.0, ti.f64)
        cc = ti.cast(0.0, ti.f64)
        act = ti.cast(0.0, ti.f64)
        for i in range(b * B, ti.min(n, (b + 1) * B)):
            k = ti.cast(sw.ke[i], ti.f64)
            ke += k
            kmax = ti.max(kmax, k)
            w += ti.cast(sw.w_obs[i], ti.f64)
            dmn = ti.min(dmn, ti.cast(sw.dmin[i], ti.f64))
            near += ti.cast(sw.near[i], ti.f64)
            if sw.sub[i] >= 0:
                v = sw.v[i]
                vx += ti.cast(v[0], ti.f64)
                vy += ti.cast(v[1], ti.f64)
                p = sw.psi[i]
                ss += ti.cast(ti.sin(p), ti.f64)
                cc += ti.cast(ti.cos(p), ti.f64)
                act += 1.0
        mp.uav[b, KE] = ke
        mp.uav[b, W] = w
        mp.uav[b, DMIN] = dmn
        mp.uav[b, NEAR] = near
        mp.uav[b, KEMAX] = kmax
        mp.uav[b, VX] = vx
        mp.uav[b, VY] = vy
        mp.uav[b, SIN] = ss
        mp.uav[b, COS] = cc
        mp.uav[b, ACTIVE] = act


@ti.kernel
def uav_deviation_partials(sw: ti.template(), mp: ti.template(), n: ti.i32, B: ti.i32,
                           vmx: ti.f64, vmy: ti.f64, mean_yaw: ti.f64):
    """Block maxima of |v - mean v| and of |wrap(psi - mean yaw)| (second pass),
    and the histogram of the yaw deviations [deg]."""
    for b in range((n + B - 1) // B):
        vdev = ti.cast(0.0, ti.f64)
        ydev = ti.cast(0.0, ti.f64)
        for i in range(b * B, ti.min(n, (b + 1) * B)):
            if sw.sub[i] >= 0:
                v = sw.v[i]
                dx = ti.cast(v[0], ti.f64) - vmx
                dy = ti.cast(v[1], ti.f64) - vmy
                vdev = ti.max(vdev, ti.sqrt(dx * dx + dy * dy))
                yd = ti.abs(wrap(ti.cast(sw.psi[i], ti.f64) - mean_yaw))
                ydev = ti.max(ydev, yd)
                ti.atomic_add(mp.yaw_hist[hist_bin(yd * 57.29577951308232,
                                                   mp.yaw_hist.shape[0])], 1)
        mp.uav[b, VDEV] = vdev
        mp.uav[b, YDEV] = ydev


@ti.kernel
def node_partials(gr: ti.template(), mp: ti.template(), lo: ti.i32, hi: ti.i32, B: ti.i32,
                  row: ti.i32):
    """Block max of err_max and sums of err_sum and energy over nodes ``lo:hi`` into mp.node[row]."""
    for b in range((hi - lo + B - 1) // B):
        emax = ti.cast(0.0, ti.f64)
        esum = ti.cast(0.0, ti.f64)
        en = ti.cast(0.0, ti.f64)
        for k in range(lo + b * B, ti.min(hi, lo + (b + 1) * B)):
            emax = ti.max(emax, ti.cast(gr.err_max[k], ti.f64))
            esum += ti.cast(gr.err_sum[k], ti.f64)
            en += ti.cast(gr.energy[k], ti.f64)
        mp.node[row, b, EMAX] = emax
        mp.node[row, b, ESUM] = esum
        mp.node[row, b, ENERGY] = en
