"""Yaw consensus kernels (MODEL.md section 4): one reduction per group per level.

All means are circular: atan2 of summed sines and cosines; differences are
wrapped to (-pi, pi].
"""


import taichi as ti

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


@ti.kernel
def yaw_sums_level1(sw: ti.template(), gr: ti.template(), n_sub: ti.i32):
    """Per subgroup: S = (sum sin, sum cos) of its UAVs' yaws, Y = MM = mu = atan2(S)."""
    for k in range(n_sub):
        s = 0.0
        c = 0.0
        for i in range(gr.clo[k], gr.chi[k]):
            s += ti.sin(sw.psi[i])
            c += ti.cos(sw.psi[i])
        gr.S[k] = ti.Vector([s, c])
        y = ti.atan2(s, c)
        gr.Y[k] = y
        gr.MM[k] = y
        gr.mu[k] = y


@ti.kernel
def yaw_sums_upper(gr: ti.template(), lo: ti.i32, hi: ti.i32, concurrent: ti.template()):
    """Per level-m node (m >= 2), from its children.

    Sequential: S = sum of the children's S, Y = atan2(S) (circular mean of its
    UAVs), mu = circular mean of the children's Y (the group's target).
    Concurrent: MM = circular mean of the children's MM (mean of means).
    """
    for k in range(lo, hi):
        if ti.static(concurrent):
            ms = 0.0
            mc = 0.0
            for c in range(gr.clo[k], gr.chi[k]):
                ms += ti.sin(gr.MM[c])
                mc += ti.cos(gr.MM[c])
            gr.MM[k] = ti.atan2(ms, mc)
        else:
            S = ti.Vector([0.0, 0.0])
            ys = 0.0
            yc = 0.0
            for c in range(gr.clo[k], gr.chi[k]):
                S += gr.S[c]
                ys += ti.sin(gr.Y[c])
                yc += ti.cos(gr.Y[c])
            gr.S[k] = S
            gr.Y[k] = ti.atan2(S[0], S[1])
            gr.mu[k] = ti.atan2(ys, yc)


@ti.kernel
def target_down(gr: ti.template(), lo: ti.i32, hi: ti.i32, top: ti.i32):
    """tgt of level nodes ``lo:hi``: their own mu (top = 1) or their parent's tgt."""
    for k in range(lo, hi):
        if top == 1:
            gr.tgt[k] = gr.mu[k]
        else:
            gr.tgt[k] = gr.tgt[gr.parent[k]]


@ti.kernel
def yaw_update(sw: ti.template(), gr: ti.template(), n_sub: ti.i32, concurrent: ti.i32,
               root: ti.i32, kappa: float, max_turn: float):
    """One consensus step for the UAVs of every subgroup, which also refreshes the
    subgroups' S, Y, MM, mu from the new yaws (ready for the next step).

    Sequential: target = tgt of the subgroup (pushed down by :func:`target_down`).
    Concurrent: target = MM of the root (mean of means).
    psi <- wrap(psi + clip(kappa * wrap(target - psi), +-max_turn)); max_turn <= 0: no limit.
    max_yaw_dev = max |wrap(target - psi)| before the update (the agreement test).
    """
    sw.max_yaw_dev[None] = 0.0
    for k in range(n_sub):
        target = gr.MM[root] if concurrent == 1 else gr.tgt[k]
        s = 0.0
        c = 0.0
        dev = 0.0
        for i in range(gr.clo[k], gr.chi[k]):
            psi = sw.psi[i]
            err = wrap_near(target - psi)          # both in (-pi, pi]
            dev = ti.max(dev, ti.abs(err))
            step = kappa * err
            if max_turn > 0:
                step = ti.min(ti.max(step, -max_turn), max_turn)
            p = wrap_near(psi + step)
            sw.psi[i] = p
            s += ti.sin(p)
            c += ti.cos(p)
        ti.atomic_max(sw.max_yaw_dev[None], dev)   # once per subgroup
        gr.S[k] = ti.Vector([s, c])
        y = ti.atan2(s, c)
        gr.Y[k] = y
        gr.MM[k] = y
        gr.mu[k] = y
