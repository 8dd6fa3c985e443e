"""Collision avoidance: UAV-UAV repulsion within r0 and the static disc obstacles.

The one place a collision force is computed (docs/model.md section 3). A
UAV's sum over its neighbours runs in 64-bit fixed point (units ``1 / fx`` for
forces and ``1 / wx`` for energies, :func:`fixed_point_scales`): integer sums do
not depend on the order in which the grid hands over the candidates, so the
result is the same for any thread count. Distances are clamped to
``d >= dmin``; coincident points get a deterministic, antisymmetric separating
direction (:func:`pair_dir`).

Parameters travel as one block, :func:`params` (a ``ti.Struct`` built in the
kernel from its keyword arguments). Build it inside the kernel's outer loop, per
iteration, like :func:`kernels.grid.grid_view`: values made before that loop are
kept in memory the loop re-reads, values made inside it stay in registers (at
10^5 UAVs the difference is about 8% of the formation step).
"""

import math

import taichi as ti

TWO_PI = 6.283185307179586
HASH_A = 0x9E3779B1
HASH_B = 0x85EBCA77
MAX_TERMS_LOG2 = 20     # fixed point sums stay exact for up to 2^20 neighbours within r0


@ti.func
def params(n_active: ti.i32, n_discs: ti.i32, eta: float, eta_lin: float, r0: float,
           dmin: float, safety: float, fx: float, wx: float):
    """The collision parameters as one block: UAV slots >= n_active are frozen;
    ``eta r0 / d - eta_lin`` is the force law (see :func:`avoid_term`); pairs closer
    than ``safety`` are near misses."""
    return ti.Struct(n_active=n_active, n_discs=n_discs, eta=eta, eta_lin=eta_lin, r0=r0,
                     r0sq=r0 * r0, dmin=dmin, safety=safety, fx=fx, wx=wx)


@ti.func
def separating_dir(ia: ti.i32, ib: ti.i32, D: ti.template()):
    """Unit vector 'from a to b' (D = 2 or 3 components) for coincident a, b: fixed per
    pair, antisymmetric."""
    lo = ti.cast(ti.min(ia, ib), ti.u32)
    hi = ti.cast(ti.max(ia, ib), ti.u32)
    h = (lo * ti.u32(HASH_A)) ^ (hi * ti.u32(HASH_B))
    h ^= h >> ti.u32(15)
    h *= ti.u32(0x2C1B3C6D)
    h ^= h >> ti.u32(12)
    ang = ti.cast(h >> ti.u32(8), float) * (TWO_PI / 16777216.0)
    s = 1.0 if ia < ib else -1.0
    return unit_of_hash(h, ang, D) * s


@ti.func
def unit_of_hash(h, ang, D: ti.template()):
    """The unit vector at angle ``ang`` in the plane; in 3-D uniform on the sphere, its
    height z from more bits of the hash ``h``."""
    if ti.static(D == 3):
        h2 = h * ti.u32(0x2C1B3C6D)
        h2 ^= h2 >> ti.u32(15)
        z = ti.cast(h2 >> ti.u32(8), float) * (2.0 / 16777216.0) - 1.0
        rho = ti.sqrt(ti.max(1.0 - z * z, 0.0))
        return ti.Vector([rho * ti.cos(ang), rho * ti.sin(ang), z])
    else:
        return ti.Vector([ti.cos(ang), ti.sin(ang)])


@ti.func
def pair_dir(diff, dist, ia: ti.i32, ib: ti.i32):
    """Unit vector from a to b; ``diff`` = X_b - X_a, ``dist`` = |diff|."""
    res = ti.Vector.zero(float, diff.n)
    if dist > 0:
        res = diff / dist
    else:
        res = separating_dir(ia, ib, diff.n)
    return res


@ti.func
def surface_term(surf: float, u, c, f, w):
    """Add the repulsion of an obstacle surface at distance ``surf`` along the unit
    vector ``u`` (pointing away from it) to (f, w), if closer than r0."""
    if surf < c.r0:
        s = ti.max(surf, c.dmin)
        f += (c.eta * c.r0 / s - c.eta_lin) * u
        w += -c.eta * c.r0 * ti.log(s / c.r0) + c.eta_lin * (s - c.r0)
    return f, w


@ti.func
def obstacle_offset(p, row):
    """(p - the obstacle's nearest axis point, radius) for an obstacle row (see
    kernels.fields.ObstacleFields): a disc in 2-D; a sphere or, ignoring height, a
    vertical cylinder in 3-D."""
    if ti.static(p.n == 3):
        diff = p - ti.Vector([row[0], row[1], row[2]])
        if row[4] > 0.5:
            diff[2] = 0.0
        return diff, row[3]
    else:
        return p - ti.Vector([row[0], row[1]]), row[2]


@ti.func
def disc_repulsion(p, od: ti.template(), c):
    """Force [m/s^2] and energy of the static obstacles on a UAV at p (``c``: :func:`params`;
    ``eta_lin``: see :func:`avoid_term`): discs in 2-D; spheres, vertical cylinders and
    the floor in 3-D. ``d`` is the distance to the obstacle's surface."""
    f = ti.Vector.zero(float, p.n)
    w = 0.0
    for q in range(c.n_discs):
        row = od.disc[q]
        diff, rad = obstacle_offset(p, row)
        dc = diff.norm()
        surf = dc - rad
        if surf < c.r0:
            u = ti.Vector.zero(float, p.n)
            u[0] = 1.0
            if dc > 0:
                u = diff / dc
            f, w = surface_term(surf, u, c, f, w)
    if ti.static(p.n == 3):
        fl = od.floor[None]
        if fl[0] > 0.5:
            f, w = surface_term(p[2] - fl[1], ti.Vector([0.0, 0.0, 1.0]), c, f, w)
    return f, w


@ti.func
def avoid_acc(c, D: ti.template()):
    """An empty accumulator of :func:`avoid_term` in D dimensions: force and energy (fixed
    point), minimum distance (r0: none closer), near misses."""
    return ti.Struct(fo=ti.Vector.zero(ti.i64, D), w=ti.cast(0, ti.i64), dmn=c.r0, near=0)


@ti.func
def avoid_term(c, acc, i: ti.i32, j: ti.i32, diff, d2, slo: ti.i32, shi: ti.i32,
               with_metrics: ti.template()):
    """Add candidate j (``diff`` = x_j - x_i, ``d2`` = |diff|^2) to UAV i's collision
    avoidance (non-siblings only: j outside ``slo:shi``) and metric terms; returns acc.

    The force is ``eta r0 / d - eta_lin`` along the pair: ``eta_lin = 0`` is the
    paper's law (a jump from eta to 0 at r0), ``eta_lin = eta`` the continuous one
    (zero at r0); its energy is ``-eta r0 ln(d / r0) + eta_lin (d - r0)``, counted
    for j > i. Every pair within r0 (siblings too) counts for the minimum distance,
    pairs under ``safety`` as near misses (j > i); pairs of two frozen UAVs
    (constant) are left out of the metrics.
    """
    if d2 < c.r0sq and j != i:
        dist = ti.sqrt(d2)
        both_frozen = i >= c.n_active and j >= c.n_active
        if ti.static(with_metrics):
            if not both_frozen:
                acc.dmn = ti.min(acc.dmn, dist)
                if j > i and dist < c.safety:
                    acc.near += 1
        if j < slo or j >= shi:
            u = pair_dir(diff, dist, i, j)
            dc = ti.max(dist, c.dmin)
            acc.fo -= ti.cast(((c.eta * c.r0 / dc - c.eta_lin) * c.fx) * u, ti.i64)
            if ti.static(with_metrics):
                if j > i and not both_frozen:
                    acc.w += ti.cast((-c.eta * c.r0 * ti.log(dc / c.r0)
                                      + c.eta_lin * (dc - c.r0)) * c.wx, ti.i64)
    return acc


@ti.func
def avoid_pair(ctx, acc, j, xj, with_metrics: ti.template()):
    """:func:`kernels.grid.gather` work for one UAV ``ctx.i`` at ``ctx.xi``, siblings
    ``ctx.slo:ctx.shi``."""
    diff = xj - ctx.xi
    return avoid_term(ctx.c, acc, ctx.i, j, diff, diff.norm_sqr(), ctx.slo, ctx.shi,
                      with_metrics)


@ti.func
def sibling_metrics(xa, xb, c, ma, mb, qa):
    """Metric terms of a sibling pair a < b: both minimum distances, a's near misses."""
    d2 = (xb - xa).norm_sqr()
    if d2 < c.r0sq:
        dist = ti.sqrt(d2)
        ma = ti.min(ma, dist)
        mb = ti.min(mb, dist)
        if dist < c.safety:
            qa += 1
    return ma, mb, qa


@ti.func
def finish_uav(sw: ti.template(), od: ti.template(), i: ti.i32, f_layer, acc, c,
               with_metrics: ti.template()):
    """f = collision (fixed point acc.fo) + discs + ``f_layer`` into sw.f[i] (and the
    metric terms)."""
    fd, wd = disc_repulsion(sw.x[i], od, c)
    sw.f[i] = ti.cast(acc.fo, float) * (1.0 / c.fx) + fd + f_layer
    if ti.static(with_metrics):
        sw.w_obs[i] = ti.cast(acc.w, float) * (1.0 / c.wx) + wd
        sw.dmin[i] = acc.dmn
        sw.near[i] = acc.near


def fixed_point_scales(eta: float, r0: float, dmin: float) -> tuple[float, float]:
    """Units (fx, wx) of the fixed-point collision sums: powers of two such that
    2^20 terms of the largest size (eta r0 / dmin for a force, eta r0 ln(r0 / dmin)
    for an energy) fit in 62 bits.

    Every collision term is at least eta (at distance r0) and the config keeps
    dmin >= 1e-6 r0, so a term's resolution 1/fx is about 2^-21 of the smallest term
    or finer (near float32 rounding, 2^-24); with the defaults it is 2^-29 m/s^2.
    """
    def scale(biggest: float) -> float:
        return 2.0 ** min(32, math.floor(62 - MAX_TERMS_LOG2 - math.log2(max(biggest, 1e-30))))

    return scale(eta * r0 / dmin), scale(eta * r0 * max(math.log(r0 / dmin), 1.0))
