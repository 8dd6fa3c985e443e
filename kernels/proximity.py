"""Proximity-graph metrics for every controller (docs/model.md section 6): the
graph has an edge for every pair of active UAVs closer than r.

:func:`proximity_partials` reduces, per block of ``B`` slots (fixed order, so
bitwise repeatable): the sum over pairs of (|q_i - q_j| - d)^2 / d^2, the
number of pairs, and the sum and maximum of the neighbour counts.
:func:`components_init` / :func:`components_hook` / :func:`components_count`
count the graph's connected components by union-find: hooking the larger root
under the smaller (an integer ``atomic_min``) and compressing, until a round
hooks nothing; the result does not depend on the thread count.
"""

import taichi as ti

from .grid import gather, grid_view, reach

DEV_FX = 2.0 ** 32      # fixed point of the deviation terms (each <= (range_ratio - 1)^2 + 1)


@ti.func
def prox_pair(ctx, acc, j, xj, opts: ti.template()):
    if j != ctx.i and j < ctx.n_active:
        d2 = (xj - ctx.xi).norm_sqr()
        if d2 < ctx.r2:
            acc.nbr += 1
            if j > ctx.i:
                e = (ti.sqrt(d2) - ctx.d) / ctx.d
                acc.dev += ti.cast(e * e * DEV_FX, ti.i64)
                acc.pairs += 1
    return acc


@ti.kernel
def proximity_partials(sw: ti.template(), gd: ti.template(), part: ti.template(),
                       n_active: ti.i32, B: ti.i32, d: float, r: float):
    """part[b] = (sum of deviation terms, pairs, sum of neighbour counts, max count) of
    the active slots of block b."""
    for b in range((n_active + B - 1) // B):
        gm, inv = grid_view(gd)
        dev = ti.cast(0.0, ti.f64)
        pairs = ti.cast(0.0, ti.f64)
        nsum = ti.cast(0.0, ti.f64)
        nmax = 0
        for i in range(b * B, ti.min(n_active, (b + 1) * B)):
            xi = sw.x[i]
            c0, c1 = reach(gm, inv, xi, r)
            acc = gather(gd, sw.x, gm, inv, c0, c1, prox_pair,
                         ti.Struct(i=i, xi=xi, r2=r * r, d=d, n_active=n_active),
                         ti.Struct(dev=ti.cast(0, ti.i64), pairs=0, nbr=0), None, True)
            dev += ti.cast(acc.dev, ti.f64) * (1.0 / DEV_FX)
            pairs += ti.cast(acc.pairs, ti.f64)
            nsum += ti.cast(acc.nbr, ti.f64)
            nmax = ti.max(nmax, acc.nbr)
        part[b] = ti.Vector([dev, pairs, nsum, ti.cast(nmax, ti.f64)], ti.f64)


@ti.func
def find(labels: ti.template(), i: ti.i32) -> ti.i32:
    k = i
    while labels[k] != k:
        k = labels[k]
    return k


@ti.kernel
def components_init(labels: ti.template(), n_active: ti.i32):
    for i in range(n_active):
        labels[i] = i


@ti.func
def hook_pair(ctx, acc, j, xj, opts: ti.template()):
    if j > ctx.i and j < ctx.n_active and (xj - ctx.xi).norm_sqr() < ctx.r2:
        ri = find(opts[0], ctx.i)
        rj = find(opts[0], j)
        if ri != rj:
            ti.atomic_min(opts[0][ti.max(ri, rj)], ti.min(ri, rj))
            acc += 1
    return acc


@ti.kernel
def components_hook(sw: ti.template(), gd: ti.template(), labels: ti.template(),
                    n_active: ti.i32, r: float) -> ti.i32:
    """One round: every edge whose ends have different roots hooks the larger root
    under the smaller; then every label points at its root. Returns the hooks made."""
    hooks = 0
    for i in range(n_active):
        gm, inv = grid_view(gd)
        xi = sw.x[i]
        c0, c1 = reach(gm, inv, xi, r)
        hooks += gather(gd, sw.x, gm, inv, c0, c1, hook_pair,
                        ti.Struct(i=i, xi=xi, r2=r * r, n_active=n_active), 0, (labels,), True)
    for i in range(n_active):
        labels[i] = find(labels, i)
    return hooks


@ti.kernel
def components_count(labels: ti.template(), n_active: ti.i32) -> ti.i32:
    roots = 0
    for i in range(n_active):
        if labels[i] == i:
            roots += 1
    return roots
