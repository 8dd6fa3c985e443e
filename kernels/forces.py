"""Formation kernels: centroids, layer forces, obstacle repulsion, integration.

Every kernel is a gather: each thread writes only the entries it owns, and
sums run in a fixed order, so results are bitwise repeatable for any thread
count. Distances in forces are clamped to ``d >= dmin``; coincident points get
a deterministic, antisymmetric separating direction (:func:`pair_dir`).
"""


import taichi as ti

from .metrics import hist_bin
from .grid import in_cell, n_segments, reach, segment

TWO_PI = 6.283185307179586
HASH_A = 0x9E3779B1
HASH_B = 0x85EBCA77


@ti.func
def separating_dir(ia: ti.i32, ib: ti.i32):
    """Unit vector 'from a to b' for coincident a, b: fixed per pair, antisymmetric."""
    lo = ti.cast(ti.min(ia, ib), ti.u32)
    hi = ti.cast(ti.max(ia, ib), ti.u32)
    h = (lo * ti.u32(HASH_A)) ^ (hi * ti.u32(HASH_B))
    h ^= h >> ti.u32(15)
    h *= ti.u32(0x2C1B3C6D)
    h ^= h >> ti.u32(12)
    ang = ti.cast(h >> ti.u32(8), float) * (TWO_PI / 16777216.0)
    s = 1.0 if ia < ib else -1.0
    return ti.Vector([ti.cos(ang), ti.sin(ang)]) * s


@ti.func
def pair_dir(diff, dist, ia: ti.i32, ib: ti.i32):
    """Unit vector from a to b; ``diff`` = X_b - X_a, ``dist`` = |diff|."""
    res = ti.Vector([0.0, 0.0])
    if dist > 0:
        res = diff / dist
    else:
        res = separating_dir(ia, ib)
    return res


@ti.func
def layer_pair(Xa, Xb, ia: ti.i32, ib: ti.i32, r: float, zeta: float, dmin: float):
    """Layer potential between siblings a and b (MODEL.md section 3).

    Returns (force on a (vec2), |D - r|, V(D) = zeta (D ln(D/r) - D + r)),
    with D clamped to >= dmin.
    """
    diff = Xb - Xa
    dist = diff.norm()
    u = pair_dir(diff, dist, ia, ib)
    dc = ti.max(dist, dmin)
    lg = ti.log(dc / r)
    return zeta * lg * u, ti.abs(dist - r), zeta * (dc * lg - dc + r)


@ti.kernel
def centroids_upper(gr: ti.template(), lo: ti.i32, hi: ti.i32):
    """Centroid of level-m nodes ``lo:hi`` from their (already computed) children."""
    for k in range(lo, hi):
        acc = ti.Vector([0.0, 0.0])
        for c in range(gr.clo[k], gr.chi[k]):
            acc += gr.size[c] * gr.X[c]
        gr.X[k] = acc / gr.size[k]


@ti.kernel
def layer1_forces(sw: ti.template(), gr: ti.template(), mp: ti.template(), n_sub: ti.i32,
                  zeta: float, dmin: float, with_metrics: ti.template()):
    """Layer-1 force on every UAV from its subgroup siblings, into ``sw.f1``, and the
    subgroup centroids ``gr.X``.

    One thread per subgroup computes each pair once. With metrics, also the
    subgroup's err_max, err_sum and pair energy.
    """
    for k in range(n_sub):
        lo, hi = gr.clo[k], gr.chi[k]
        r = gr.r[k]
        emax = 0.0
        esum = 0.0
        en = 0.0
        if hi - lo == 3:                     # the common triangle, all in registers
            x0, x1, x2 = sw.x[lo], sw.x[lo + 1], sw.x[lo + 2]
            gr.X[k] = (x0 + x1 + x2) / 3.0
            f01, e01, p01 = layer_pair(x0, x1, lo, lo + 1, r, zeta, dmin)
            f02, e02, p02 = layer_pair(x0, x2, lo, lo + 2, r, zeta, dmin)
            f12, e12, p12 = layer_pair(x1, x2, lo + 1, lo + 2, r, zeta, dmin)
            sw.f1[lo] = f01 + f02
            sw.f1[lo + 1] = f12 - f01
            sw.f1[lo + 2] = -f02 - f12
            if ti.static(with_metrics):
                emax = ti.max(e01, ti.max(e02, e12))
                esum = e01 + e02 + e12
                en = p01 + p02 + p12
                nb = mp.err_hist.shape[1]
                ti.atomic_add(mp.err_hist[1, hist_bin(e01, nb)], 1)
                ti.atomic_add(mp.err_hist[1, hist_bin(e02, nb)], 1)
                ti.atomic_add(mp.err_hist[1, hist_bin(e12, nb)], 1)
        else:
            acc = ti.Vector([0.0, 0.0])
            for i in range(lo, hi):
                sw.f1[i] = ti.Vector([0.0, 0.0])
                acc += sw.x[i]
            gr.X[k] = acc / gr.size[k]
            for a in range(lo, hi):
                xa = sw.x[a]
                fa = ti.Vector([0.0, 0.0])
                for b in range(a + 1, hi):
                    f, err, pot = layer_pair(xa, sw.x[b], a, b, r, zeta, dmin)
                    fa += f
                    sw.f1[b] -= f
                    if ti.static(with_metrics):
                        emax = ti.max(emax, err)
                        esum += err
                        en += pot
                        ti.atomic_add(mp.err_hist[1, hist_bin(err, mp.err_hist.shape[1])], 1)
                sw.f1[a] += fa
        if ti.static(with_metrics):
            gr.err_max[k] = emax
            gr.err_sum[k] = esum
            gr.energy[k] = en


@ti.kernel
def upper_layer_forces(gr: ti.template(), mp: ti.template(), lo: ti.i32, hi: ti.i32,
                       zeta: float, dmin: float, with_metrics: ti.template()):
    """Layer-m force (m >= 2) on every child of the groups ``lo:hi``, into ``gr.F``.

    With metrics, pair energies are weighted by the mean size of the two nodes.
    """
    for k in range(lo, hi):
        clo, chi = gr.clo[k], gr.chi[k]
        r = gr.r[k]
        emax = 0.0
        esum = 0.0
        en = 0.0
        if chi - clo == 3:                   # the common case, all in registers
            a, b, c = clo, clo + 1, clo + 2
            xa, xb, xc = gr.X[a], gr.X[b], gr.X[c]
            fab, eab, pab = layer_pair(xa, xb, a, b, r, zeta, dmin)
            fac, eac, pac = layer_pair(xa, xc, a, c, r, zeta, dmin)
            fbc, ebc, pbc = layer_pair(xb, xc, b, c, r, zeta, dmin)
            gr.F[a] = fab + fac
            gr.F[b] = fbc - fab
            gr.F[c] = -fac - fbc
            if ti.static(with_metrics):
                sa, sb, sc = gr.size[a], gr.size[b], gr.size[c]
                emax = ti.max(eab, ti.max(eac, ebc))
                esum = eab + eac + ebc
                en = 0.5 * ((sa + sb) * pab + (sa + sc) * pac + (sb + sc) * pbc)
                nb = mp.err_hist.shape[1]
                lev = gr.level[k]
                ti.atomic_add(mp.err_hist[lev, hist_bin(eab, nb)], 1)
                ti.atomic_add(mp.err_hist[lev, hist_bin(eac, nb)], 1)
                ti.atomic_add(mp.err_hist[lev, hist_bin(ebc, nb)], 1)
        else:
            for q in range(clo, chi):
                gr.F[q] = ti.Vector([0.0, 0.0])
            for a in range(clo, chi):
                xa = gr.X[a]
                fa = ti.Vector([0.0, 0.0])
                for b in range(a + 1, chi):
                    f, err, pot = layer_pair(xa, gr.X[b], a, b, r, zeta, dmin)
                    fa += f
                    gr.F[b] -= f
                    if ti.static(with_metrics):
                        emax = ti.max(emax, err)
                        esum += err
                        en += 0.5 * (gr.size[a] + gr.size[b]) * pot
                        ti.atomic_add(mp.err_hist[gr.level[k], hist_bin(err, mp.err_hist.shape[1])],
                                      1)
                gr.F[a] += fa
        if ti.static(with_metrics):
            gr.err_max[k] = emax
            gr.err_sum[k] = esum
            gr.energy[k] = en


@ti.kernel
def push_down(gr: ti.template(), lo: ti.i32, hi: ti.i32, top: ti.i32):
    """Facc = F + Facc(parent) for level nodes ``lo:hi``; ``top``=1 at level L-1."""
    for k in range(lo, hi):
        acc = gr.F[k]
        if top == 0:
            acc += gr.Facc[gr.parent[k]]
        gr.Facc[k] = acc


@ti.func
def disc_repulsion(p, od: ti.template(), n_discs: ti.i32, eta: float, r0: float, dmin: float):
    """Force [m/s^2] and energy of the static discs on a UAV at p."""
    f = ti.Vector([0.0, 0.0])
    w = 0.0
    for q in range(n_discs):
        d3 = od.disc[q]
        diff = p - ti.Vector([d3[0], d3[1]])
        dc = diff.norm()
        surf = dc - d3[2]
        if surf < r0:
            u = ti.Vector([1.0, 0.0])
            if dc > 0:
                u = diff / dc
            s = ti.max(surf, dmin)
            f += eta * r0 / s * u
            w += -eta * r0 * ti.log(s / r0)
    return f, w


@ti.kernel
def formation_forces(sw: ti.template(), gr: ti.template(), gd: ti.template(),
                     od: ti.template(), n: ti.i32, n_layers: ti.i32, n_discs: ti.i32,
                     eta: float, r0: float, dmin: float, safety: float,
                     with_metrics: ti.template()):
    """Formation force per UAV (no damping) into ``sw.f``.

    Gathers, per UAV, the collision avoidance of every non-sibling UAV closer
    than r0 through the grid (the cells its r0-disc touches), the static discs and
    the layer forces (``sw.f1`` + ``gr.Facc`` of its subgroup). With metrics:
    per-UAV kinetic energy, obstacle energy (each pair once), minimum distance
    to any UAV within r0 (r0 if none) and near-miss count (pairs once); pairs of
    two frozen UAVs (constant) are left out of the metrics.
    """
    r0sq = r0 * r0
    for i in range(n):
        xi = sw.x[i]
        si = sw.sub[i]
        c0, c1 = reach(gd, xi, r0)
        fo = ti.Vector([0.0, 0.0])
        w = 0.0
        dmn = r0
        near = 0
        for cy in range(c0[1], c1[1] + 1):
            for q in range(n_segments(gd, c0, c1)):
                lo, hi = segment(gd, c0, c1, cy, q)
                for e in range(lo, hi):
                    j = gd.sorted[e]
                    xj = sw.x[j]
                    diff = xj - xi
                    d2 = diff.norm_sqr()
                    if d2 < r0sq and j != i and in_cell(gd, xj, c0[0] + q, cy) == 1:
                        dist = ti.sqrt(d2)
                        if ti.static(with_metrics):
                            if si >= 0 or sw.sub[j] >= 0:     # not two frozen UAVs
                                dmn = ti.min(dmn, dist)
                                if j > i and dist < safety:
                                    near += 1
                        if si < 0 or sw.sub[j] != si:
                            u = pair_dir(diff, dist, i, j)
                            dc = ti.max(dist, dmin)
                            fo -= eta * r0 / dc * u
                            if ti.static(with_metrics):
                                if j > i and (si >= 0 or sw.sub[j] >= 0):
                                    w += -eta * r0 * ti.log(dc / r0)
        fd, wd = disc_repulsion(xi, od, n_discs, eta, r0, dmin)
        f = fo + fd
        if si >= 0 and n_layers >= 1:
            f += sw.f1[i]
            if n_layers >= 2:
                f += gr.Facc[si]
        sw.f[i] = f
        if ti.static(with_metrics):
            sw.ke[i] = 0.5 * sw.v[i].norm_sqr()
            sw.w_obs[i] = w + wd
            sw.dmin[i] = dmn
            sw.near[i] = near


@ti.kernel
def integrate(sw: ti.template(), n: ti.i32, k1: float, dt: float, v_cruise: float,
              a_max: float, v_max: float):
    """Semi-implicit Euler for every active UAV (frozen ones, sub < 0, stay put).

    u = f - k1 (v - v_cruise (cos psi, sin psi)), |u| <= a_max and |v| <= v_max
    when those are > 0; then v += dt u, x += dt v.
    """
    for i in range(n):
        if sw.sub[i] >= 0:
            vi = sw.v[i]
            u = sw.f[i] - k1 * vi
            if v_cruise != 0:
                th = sw.psi[i]
                u += (k1 * v_cruise) * ti.Vector([ti.cos(th), ti.sin(th)])
            if a_max > 0:
                un = u.norm()
                if un > a_max:
                    u *= a_max / un
            vi += dt * u
            if v_max > 0:
                vn = vi.norm()
                if vn > v_max:
                    vi *= v_max / vn
            sw.v[i] = vi
            sw.x[i] += dt * vi


@ti.func
def is_finite(v) -> ti.i32:
    """Bit test (robust under fast math): exponent bits not all ones."""
    bits = ti.bit_cast(ti.cast(v, ti.f64), ti.i64)
    return ti.cast(((bits >> 52) & 0x7FF) != 0x7FF, ti.i32)


@ti.kernel
def guard_check(sw: ti.template(), n: ti.i32):
    """max_speed = largest |v|; n_nonfinite = UAVs with a non-finite (or > 1e30) x or v."""
    sw.max_speed[None] = 0.0
    sw.n_nonfinite[None] = 0
    for i in range(n):
        xi = sw.x[i]
        vi = sw.v[i]
        bad = 0
        for d in ti.static(range(2)):
            if is_finite(xi[d]) == 0 or is_finite(vi[d]) == 0 or ti.abs(xi[d]) > 1e30:
                bad = 1
        if bad == 1:
            sw.n_nonfinite[None] += 1
        else:
            ti.atomic_max(sw.max_speed[None], vi.norm())
