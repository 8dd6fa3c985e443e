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
def yaw_sums_upper(gr: ti.template(), lo: ti.i32, hi: ti.i32):
    """Per level-m node (m >= 2): S from its children, Y = atan2(S) (mean of its UAVs),
    MM = circular mean of the children's MM, mu = circular mean of the children's Y."""
    for k in range(lo, hi):
        S = ti.Vector([0.0, 0.0])
        ms = 0.0
        mc = 0.0
        ys = 0.0
        yc = 0.0
        for c in range(gr.clo[k], gr.chi[k]):
            S += gr.S[c]
            ms += ti.sin(gr.MM[c])
            mc += ti.cos(gr.MM[c])
            ys += ti.sin(gr.Y[c])
            yc += ti.cos(gr.Y[c])
        gr.S[k] = S
        gr.Y[k] = ti.atan2(S[0], S[1])
        gr.MM[k] = ti.atan2(ms, mc)
        gr.mu[k] = ti.atan2(ys, yc)


@ti.kernel
def yaw_update(sw: ti.template(), gr: ti.template(), n: ti.i32, layer: ti.i32,
               root: ti.i32, kappa: float, max_turn: float):
    """One consensus step for every active UAV.

    layer >= 1 (sequential): target = mu of the UAV's level-``layer`` group.
    layer == 0 (concurrent): target = MM of the root (mean of means).
    psi <- wrap(psi + clip(kappa * wrap(target - psi), +-max_turn)); max_turn <= 0: no limit.
    scalars[2] = max |wrap(target - psi)| before the update (the agreement test).
    """
    sw.scalars[2] = 0.0
    for i in range(n):
        a = sw.sub[i]
        if a >= 0:
            target = 0.0
            if layer == 0:
                target = gr.MM[root]
            else:
                for _ in range(layer - 1):
                    a = gr.parent[a]
                target = gr.mu[a]
            err = wrap(target - sw.psi[i])
            ti.atomic_max(sw.scalars[2], ti.abs(err))
            step = kappa * err
            if max_turn > 0:
                step = ti.min(ti.max(step, -max_turn), max_turn)
            sw.psi[i] = wrap(sw.psi[i] + step)
