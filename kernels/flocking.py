"""The Olfati-Saber flocking controller's forces (R. Olfati-Saber, IEEE TAC 51(3),
2006, algorithm 2; docs/model.md section 8), and the Vicsek heading step.

u_i = u_alpha (lattice: gradient of the pair potential and velocity consensus
over the neighbours within r) + u_beta (disc obstacles as beta agents) +
u_gamma (navigational feedback toward a reference point). Sums over neighbours
run in 64-bit fixed point (units ``1 / fx``), so the result does not depend on
the order in which the grid hands the candidates over. The neighbour walk is
:func:`kernels.grid.gather`; the parameters travel as one ``ti.Struct``
(:func:`params`).
"""

import taichi as ti

from .consensus import wrap, wrap_near
from .fastmath import atan2_f, sincos_f
from .grid import gather, grid_view, reach

PI = 3.141592653589793


@ti.func
def params(eps: float, a: float, b: float, c: float, h_a: float, h_b: float, d_a: float,
           r_a: float, r: float, c1a: float, c2a: float, c1b: float, c2b: float, d_b: float,
           r_b: float, c1g: float, c2g: float, qr, pr, with_gamma: ti.i32, fx: float,
           n_active: ti.i32, n_discs: ti.i32, r0: float, safety: float):
    """The controller's parameters as one block (d_a, r_a, d_b: sigma-norms of d, r, d';
    r, r_b: the lattice's and the obstacles' ranges in metres)."""
    return ti.Struct(eps=eps, a=a, b=b, c=c, h_a=h_a, h_b=h_b, d_a=d_a, r_a=r_a, r2=r * r,
                     c1a=c1a, c2a=c2a, c1b=c1b, c2b=c2b, d_b=d_b, rb2=r_b * r_b, c1g=c1g,
                     c2g=c2g, qr=qr, pr=pr, with_gamma=with_gamma, fx=fx, n_active=n_active,
                     n_discs=n_discs, r0=r0, r0sq=r0 * r0, safety=safety)


@ti.func
def vec_of(x, y, z, D: ti.template()):
    """(x, y) or, with D = 3, (x, y, z)."""
    if ti.static(D == 3):
        return ti.Vector([x, y, z])
    else:
        return ti.Vector([x, y])


@ti.func
def bump(s, h):
    """rho_h(s): 1 on [0, h), a cosine down to 0 on [h, 1], 0 beyond."""
    res = 0.0
    if s < h:
        res = 1.0
    elif s <= 1.0:
        res = 0.5 * (1.0 + ti.cos(PI * (s - h) / (1.0 - h)))
    return res


@ti.func
def sigma1(z):
    return z / ti.sqrt(1.0 + z * z)


@ti.func
def phi(z, a, b, c):
    """The action function: ((a + b) sigma_1(z + c) + (a - b)) / 2."""
    return 0.5 * ((a + b) * sigma1(z + c) + (a - b))


@ti.func
def alpha_pair(ctx, acc, j, xj, opts: ti.template()):
    """:func:`kernels.grid.gather` work: neighbour j's lattice and velocity-consensus
    terms on UAV ``ctx.i`` (``opts`` = (swarm container, with metrics?))."""
    p = ctx.p
    if j != ctx.i:
        diff = xj - ctx.xi
        d2 = diff.norm_sqr()
        if ti.static(opts[1]):
            if d2 < p.r0sq and not (ctx.i >= p.n_active and j >= p.n_active):
                dist = ti.sqrt(d2)
                acc.dmn = ti.min(acc.dmn, dist)
                if j > ctx.i and dist < p.safety:
                    acc.near += 1
        if d2 < p.r2:
            sq = ti.sqrt(1.0 + p.eps * d2)
            s = (sq - 1.0) / p.eps                     # ||q_j - q_i||_sigma
            rho = bump(s / p.r_a, p.h_a)
            g = p.c1a * rho * phi(s - p.d_a, p.a, p.b, p.c) / sq     # phi_alpha n_ij / diff
            f = ti.Vector.zero(float, diff.n)
            if j < p.n_active:
                f = g * diff + (p.c2a * rho) * (opts[0].v[j] - ctx.vi)
            elif g < 0:                   # a frozen UAV is an obstacle: it only repels
                f = g * diff
            acc.fo += ti.cast(f * p.fx, ti.i64)
    return acc


@ti.func
def beta_terms(xi, vi, od: ti.template(), p):
    """The obstacles as beta agents: the closest point of each disc's (sphere's,
    cylinder's) boundary and its projected velocity; in 3-D also the floor's."""
    f = ti.Vector.zero(float, xi.n)
    for q in range(p.n_discs):
        y, rad = obstacle_axis_point(xi, od.disc[q])
        diff0 = xi - y
        dist0 = diff0.norm()
        if dist0 > rad:
            mu = rad / dist0
            ak = diff0 / dist0
            qhat = mu * xi + (1.0 - mu) * y
            phat = mu * (vi - ak * ak.dot(vi))
            if ti.static(xi.n == 3):
                if od.disc[q][4] > 0.5:      # a cylinder's point slides along its axis
                    phat[2] += (1.0 - mu) * vi[2]
            dq = qhat - xi
            d2 = dq.norm_sqr()
            if d2 < p.rb2:
                f += beta_term(p, dq, phat, vi)
    if ti.static(xi.n == 3):                 # the floor: the point below, the velocity
        fl = od.floor[None]                  # projected on the plane
        if fl[0] > 0.5 and xi[2] > fl[1]:    # (a UAV below the floor ignores it, as a
            dq = ti.Vector([0.0, 0.0, fl[1] - xi[2]])   # UAV inside a disc ignores the disc)
            if dq.norm_sqr() < p.rb2:
                f += beta_term(p, dq, ti.Vector([vi[0], vi[1], 0.0]), vi)
    return f


@ti.func
def beta_term(p, dq, phat, vi):
    """The force of a beta agent at ``dq`` from the UAV, moving at ``phat``."""
    d2 = dq.norm_sqr()
    sq = ti.sqrt(1.0 + p.eps * d2)
    s = (sq - 1.0) / p.eps
    rho = bump(s / p.d_b, p.h_b)
    return (p.c1b * rho * (sigma1(s - p.d_b) - 1.0) / sq) * dq + (p.c2b * rho) * (phat - vi)


@ti.func
def obstacle_axis_point(xi, row):
    """(the obstacle's centre, or for a vertical cylinder its axis point at the UAV's
    height, radius) for an obstacle row (kernels.fields.ObstacleFields)."""
    if ti.static(xi.n == 3):
        zc = row[2]
        if row[4] > 0.5:
            zc = xi[2]
        return ti.Vector([row[0], row[1], zc]), row[3]
    else:
        return ti.Vector([row[0], row[1]]), row[2]


@ti.kernel
def flocking_forces(sw: ti.template(), gd: ti.template(), od: ti.template(), n: ti.i32,
                    eps: float, a: float, b: float, c: float, h_a: float, h_b: float,
                    d_a: float, r_a: float, r: float, c1a: float, c2a: float, c1b: float,
                    c2b: float, d_b: float, r_b: float, c1g: float, c2g: float, qx: float,
                    qy: float, qz: float, px: float, py: float, pz: float, with_gamma: ti.i32,
                    fx: float,
                    n_active: ti.i32, n_discs: ti.i32, r0: float, safety: float,
                    with_metrics: ti.template(), folded: ti.template()):
    """u_alpha + u_beta + u_gamma of every slot 0..n-1 into ``sw.f`` (call with keyword
    arguments; see :func:`params`; ``folded``: ``gd.may_fold``, see
    :func:`kernels.grid.gather`). A frozen UAV (slot >= n_active) is an obstacle to the
    others: it repels within d and does not attract or enter the velocity consensus. With metrics: w_obs = 0 (the lattice potential
    has no closed form), the minimum distance to any UAV within r0 (r0 if none) and
    the near misses (pairs once)."""
    for i in range(n):
        gm, inv = grid_view(gd)
        qr = vec_of(qx, qy, qz, sw.dim)
        pr = vec_of(px, py, pz, sw.dim)
        p = params(eps, a, b, c, h_a, h_b, d_a, r_a, r, c1a, c2a, c1b, c2b, d_b, r_b, c1g, c2g,
                   qr, pr, with_gamma, fx, n_active, n_discs, r0, safety)
        xi = sw.x[i]
        vi = sw.v[i]
        c0, c1 = reach(gm, inv, xi, ti.max(r, r0))     # r0: the metrics' reach
        acc = gather(gd, sw.x, gm, inv, c0, c1, alpha_pair, ti.Struct(p=p, i=i, xi=xi, vi=vi),
                     ti.Struct(fo=ti.Vector.zero(ti.i64, sw.dim), dmn=r0, near=0),
                     (sw, with_metrics), folded)
        f = ti.cast(acc.fo, float) * (1.0 / fx) + beta_terms(xi, vi, od, p)
        if with_gamma == 1:
            e = xi - p.qr
            f += -c1g * e / ti.sqrt(1.0 + e.norm_sqr()) - c2g * (vi - p.pr)
        sw.f[i] = f
        if ti.static(with_metrics):
            sw.w_obs[i] = 0.0
            sw.dmin[i] = acc.dmn
            sw.near[i] = acc.near


@ti.func
def vicsek_pair(ctx, acc, j, xj, opts: ti.template()):
    """:func:`kernels.grid.gather` work: the yaw of j (i itself included) within the
    radius, as (sin, cos) in fixed point."""
    if (xj - ctx.xi).norm_sqr() < ctx.r2:
        s, c = sincos_f(opts[0].psi[j])
        acc += ti.cast(ti.Vector([s, c]) * ctx.fx, ti.i64)
    return acc


VICSEK_FX = 2.0 ** 40     # (sin, cos) fixed point: 2^20 neighbours fit in 61 bits


@ti.kernel
def vicsek_step(sw: ti.template(), gd: ti.template(), psi_next: ti.template(),
                n_active: ti.i32, radius: float, kappa: float, max_turn: float,
                folded: ti.template()):
    """One synchronous Vicsek step of the active UAVs: each turns toward the circular
    mean of the yaws within ``radius`` (itself included) by kappa times the error,
    at most ``max_turn`` (<= 0: no limit). max_yaw_dev = the largest |error| before
    the step. The grid must be built on the current positions (``folded``: ``gd.may_fold``)."""
    sw.max_yaw_dev[None] = 0.0
    for i in range(n_active):
        gm, inv = grid_view(gd)
        xi = sw.x[i]
        c0, c1 = reach(gm, inv, xi, radius)
        S = gather(gd, sw.x, gm, inv, c0, c1, vicsek_pair,
                   ti.Struct(xi=xi, r2=radius * radius, fx=VICSEK_FX),
                   ti.Vector([0, 0], ti.i64), (sw, False), folded)
        Sf = ti.cast(S, float) * (1.0 / VICSEK_FX)
        psi = sw.psi[i]
        err = wrap_near(atan2_f(Sf[0], Sf[1]) - psi)
        step = kappa * err
        if max_turn > 0:
            step = ti.min(ti.max(step, -max_turn), max_turn)
        psi_next[i] = wrap_near(psi + step)
        ti.atomic_max(sw.max_yaw_dev[None], ti.abs(err))
    for i in range(n_active):
        sw.psi[i] = psi_next[i]


@ti.kernel
def yaw_sum_partials(sw: ti.template(), part: ti.template(), n_active: ti.i32, B: ti.i32):
    """part[b] = (sum sin psi, sum cos psi) of the active slots of block b (float64, in order)."""
    for b in range((n_active + B - 1) // B):
        s = ti.cast(0.0, ti.f64)
        c = ti.cast(0.0, ti.f64)
        for i in range(b * B, ti.min(n_active, (b + 1) * B)):
            sp, cp = sincos_f(sw.psi[i])
            s += ti.cast(sp, ti.f64)
            c += ti.cast(cp, ti.f64)
        part[b] = ti.Vector([s, c, 0.0, 0.0], ti.f64)


@ti.kernel
def yaw_max_deviation(sw: ti.template(), n_active: ti.i32, mean: ti.f64) -> ti.f64:
    """max_i |wrap(psi_i - mean)| over the active slots (a max: order-free)."""
    dev = ti.cast(0.0, ti.f64)
    for i in range(n_active):
        ti.atomic_max(dev, ti.abs(wrap(ti.cast(sw.psi[i], ti.f64) - mean)))
    return dev
