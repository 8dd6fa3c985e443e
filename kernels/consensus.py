"""Yaw consensus kernels (MODEL.md section 4): one reduction per group per level.

All means are circular. A node keeps S = (sum sin, sum cos) of its UAVs' yaws;
its yaw is the direction of S, so a parent needs S / |S| of its children, not
an angle: an angle (atan2) is taken only where a target is needed (the groups
of the active layer, or the root for the concurrent schedule). Differences are
wrapped to (-pi, pi]. In float32, sin/cos and atan2 are polynomials
(:mod:`.fastmath`, error below 3e-7 rad); in float64 they are the library's.
"""


import taichi as ti

from .fastmath import _single, sincos_f, sincos_lanes

PI = 3.141592653589793
TWO_PI = 6.283185307179586


@ti.func
def wrap(a):
    """Angle wrapped to (-pi, pi]."""
    w = a - TWO_PI * ti.floor((a + PI) / TWO_PI)
    if w <= -PI:
        w += TWO_PI
    return w


@ti.func
def wrap_near(a):
    """wrap() for an angle already in (-3 pi, 3 pi): one comparison instead of a floor."""
    w = a
    if w > PI:
        w -= TWO_PI
    elif w <= -PI:
        w += TWO_PI
    return w


@ti.func
def same_bits(a, b) -> ti.i32:
    """Whether two floats of the default type have the same bits (so -0 differs from 0,
    and a NaN equals itself)."""
    res = 0
    if ti.static(_single()):
        res = ti.cast(ti.bit_cast(a, ti.i32) == ti.bit_cast(b, ti.i32), ti.i32)
    else:
        res = ti.cast(ti.bit_cast(a, ti.i64) == ti.bit_cast(b, ti.i64), ti.i32)
    return res


@ti.func
def unit(S):
    """Direction of a (sum sin, sum cos) vector: (sin, cos) of its angle; (0, 1) for S = 0
    (the angle atan2(0, 0) = 0)."""
    nrm = S.norm()
    res = ti.Vector([0.0, 1.0])
    if nrm > 0:
        res = S / nrm
    return res


@ti.func
def subgroup_yaw_sums(sw: ti.template(), gr: ti.template(), k: ti.i32):
    """S = (sum sin, sum cos) of subgroup k's yaws, in member order, and MMu = S / |S|."""
    s = 0.0
    c = 0.0
    for i in range(gr.clo[k], gr.chi[k]):
        si, ci = sincos_f(sw.psi[i])
        s += si
        c += ci
    S = ti.Vector([s, c])
    gr.S[k] = S
    gr.MMu[k] = unit(S)


@ti.kernel
def yaw_sums_level1(sw: ti.template(), gr: ti.template(), n_sub: ti.i32):
    """Per subgroup: S = (sum sin, sum cos) of its UAVs' yaws; MMu = S / |S|."""
    for k in range(n_sub):
        subgroup_yaw_sums(sw, gr, k)


@ti.func
def yaw_lanes(sw: ti.template(), yl: ti.template(), blk: ti.i32, n: ti.i32):
    """sin and cos of the yaws of slots LANES * blk .. (of the first n) into lane block blk.
    A whole block is loaded, computed and stored as vectors (Taichi reloads a field's
    address after every store, so stores one by one would keep the lanes apart); the
    last, partial block goes one yaw at a time."""
    W = ti.static(yl.LANES)
    i0 = blk * W
    if i0 + W <= n:
        a = ti.Vector([0.0] * W)
        for q in ti.static(range(W)):
            a[q] = sw.psi[i0 + q]
        s, c = sincos_lanes(a)
        yl.sin[blk] = s
        yl.cos[blk] = c
    else:
        for q in range(n - i0):
            s, c = sincos_f(sw.psi[i0 + q])
            yl.sin[blk][q] = s
            yl.cos[blk][q] = c


@ti.kernel
def yaw_update(sw: ti.template(), gr: ti.template(), yl: ti.template(), n: ti.i32,
               n_sub: ti.i32, concurrent: ti.i32, root: ti.i32, kappa: float,
               max_turn: float):
    """One consensus step for the UAVs of every subgroup, which also refreshes the
    subgroups' S and MMu from the new yaws (ready for the next step).

    Sequential: target = tgt of the subgroup (pushed down by a TARGET sweep, kernels/levels.py).
    Concurrent: target = mu of the root (the mean of means).
    psi <- wrap(psi + clip(kappa * wrap(target - psi), +-max_turn)); max_turn <= 0: no limit.
    max_yaw_dev = max |wrap(target - psi)| before the update (the agreement test).
    A subgroup none of whose yaws changed (a settled swarm: the steps round away)
    keeps its S and MMu: they are the sums of the same yaws, so the bits are those a
    recomputation gives (the caller makes S valid on entry: ``yaw_sums_level1``).
    The new yaws' sin and cos are computed LANES at a time into ``yl``
    (:class:`kernels.fields.YawLaneFields`; only the blocks that hold a moved
    subgroup's UAVs) and summed per moved subgroup in member order, as
    :func:`subgroup_yaw_sums` sums them.
    """
    sw.max_yaw_dev[None] = 0.0
    yl.any_moved[None] = 0
    for k in range(n_sub):
        target = gr.mu[root] if concurrent == 1 else gr.tgt[k]
        dev = 0.0
        moved = 0
        for i in range(gr.clo[k], gr.chi[k]):
            psi = sw.psi[i]
            err = wrap_near(target - psi)          # both in (-pi, pi]
            dev = ti.max(dev, ti.abs(err))
            step = kappa * err
            if max_turn > 0:
                step = ti.min(ti.max(step, -max_turn), max_turn)
            p = wrap_near(psi + step)
            if same_bits(p, psi) == 0:
                sw.psi[i] = p
                moved = 1
        ti.atomic_max(sw.max_yaw_dev[None], dev)   # once per subgroup
        yl.moved[k] = moved
        ti.atomic_max(yl.any_moved[None], moved)
    W = ti.static(yl.LANES)
    for blk in range(yl.any_moved[None] * ((n + W - 1) // W)):   # (none if no yaw moved)
        m = 0
        for i in range(blk * W, ti.min(n, (blk + 1) * W)):   # a block of no moved
            m |= yl.moved[sw.sub[i]]                           # subgroup is not read
        if m == 1:
            yaw_lanes(sw, yl, blk, n)
    for k in range(yl.any_moved[None] * n_sub):
        if yl.moved[k] == 1:   # else S holds the sums of these very yaws (valid on entry)
            s = 0.0
            c = 0.0
            for i in range(gr.clo[k], gr.chi[k]):
                s += yl.sin[i // W][i % W]
                c += yl.cos[i // W][i % W]
            S = ti.Vector([s, c])
            gr.S[k] = S
            gr.MMu[k] = unit(S)
