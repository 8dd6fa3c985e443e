"""sin/cos and atan2 for the kernels.

In float32 (the default precision) these are short polynomials, several times
faster than the library calls on the CPU, with errors at float32 rounding
level (sin/cos below 3e-7, atan2 below 3e-7 rad; tests/test_fastmath.py
checks them against numpy). In float64 they are ``ti.sin``/``ti.cos``/``ti.atan2``.
(``ti.log`` needs no replacement: the library's is as fast as a polynomial.)
The choice is made when a kernel compiles, from the backend's default float
type, which is fixed for the life of a backend.
"""

import taichi as ti

PI = 3.141592653589793
HALF_PI = 1.5707963267948966
QUARTER_PI = 0.7853981633974483
TAN_PI_8 = 0.41421356237309503


def _single() -> bool:
    from taichi.lang import impl

    return impl.get_runtime().default_fp == ti.f32


@ti.func
def _sincos_poly(b):
    """(sin b, cos b) for b in [-pi/2, pi/2]: Taylor series to b^11 and b^12 (error
    < 1e-8); b a float or a vector of them (lane by lane)."""
    z = b * b
    s = b * (1.0 + z * (-1.6666667e-1 + z * (8.3333333e-3 + z * (-1.9841270e-4 + z * (
        2.7557319e-6 + z * -2.5052108e-8)))))
    c = 1.0 + z * (-0.5 + z * (4.1666667e-2 + z * (-1.3888889e-3 + z * (2.4801587e-5 + z * (
        -2.7557319e-7 + z * 2.0876757e-9)))))
    return s, c


@ti.func
def sincos_f(a):
    """(sin a, cos a) for a in [-pi, pi]."""
    s = 0.0
    c = 0.0
    if ti.static(_single()):
        b = a                                  # reduce to [-pi/2, pi/2]: sin keeps, cos flips
        sgn = 1.0
        if a > HALF_PI:
            b = PI - a
            sgn = -1.0
        elif a < -HALF_PI:
            b = -PI - a
            sgn = -1.0
        s, c = _sincos_poly(b)
        c *= sgn
    else:
        s = ti.sin(a)
        c = ti.cos(a)
    return s, c


@ti.func
def sincos_lanes(a):
    """:func:`sincos_f` of every lane of the vector ``a`` (angles in [-pi, pi]), with its
    bits: in float32 its range reduction as selects (the same operations on the same
    values, so the same results; tests/test_consensus.py compares them bit by bit),
    which lets a block be computed in SIMD lanes (kernels/consensus.yaw_lanes); in
    float64 the library's."""
    s = a
    c = a
    if ti.static(_single()):
        hi = a > HALF_PI
        lo = a < -HALF_PI
        s, c = _sincos_poly(ti.select(hi, PI - a, ti.select(lo, -PI - a, a)))
        c = ti.select(hi | lo, -c, c)
    else:
        s = ti.sin(a)
        c = ti.cos(a)
    return s, c


@ti.func
def atan2_f(y, x):
    """atan2(y, x) in (-pi, pi] (atan2(0, 0) = 0, atan2(+-0, x < 0) = pi)."""
    res = 0.0
    if ti.static(_single()):
        ax = ti.abs(x)
        ay = ti.abs(y)
        mx = ti.max(ax, ay)
        mn = ti.min(ax, ay)
        t = 0.0
        if mx > 0:
            t = mn / mx                        # in [0, 1]
        base = 0.0
        if t > TAN_PI_8:                       # atan t = pi/4 + atan((t - 1)/(t + 1))
            base = QUARTER_PI
            t = (t - 1.0) / (t + 1.0)
        z = t * t                              # |t| <= tan(pi/8): odd minimax polynomial
        r = base + t + t * z * (-3.33329491539e-1 + z * (1.99777106478e-1 + z * (
            -1.38776856032e-1 + z * 8.05374449538e-2)))
        if ay > ax:
            r = HALF_PI - r
        if x < 0:
            r = PI - r
        if y < 0:
            r = -r
        res = r
    else:
        res = ti.atan2(y, x)
    return res

