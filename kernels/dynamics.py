"""Dynamics: the integration step and the divergence guard (docs/model.md section 2)."""

import taichi as ti

from .fastmath import sincos_f


@ti.kernel
def integrate(sw: ti.template(), n: ti.i32, k1: float, dt: float, v_cruise: float,
              a_max: float, v_max: float):
    """Semi-implicit Euler for every active UAV (frozen ones, sub < 0, stay put).

    u = f - k1 (v - v_cruise (cos psi, sin psi[, 0])), |u| <= a_max and |v| <= v_max
    when those are > 0; then v += dt u, x += dt v. (k1 = 0, v_cruise = 0: the
    force is the acceleration, as for a flat controller that damps on its own.)
    """
    for i in range(n):
        if sw.sub[i] >= 0:
            vi = sw.v[i]
            u = sw.f[i] - k1 * vi
            if v_cruise != 0:
                sp, cp = sincos_f(sw.psi[i])
                if ti.static(sw.dim == 3):      # horizontal, along the yaw
                    u += (k1 * v_cruise) * ti.Vector([cp, sp, 0.0])
                else:
                    u += (k1 * v_cruise) * ti.Vector([cp, sp])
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
        for d in ti.static(range(sw.dim)):
            if is_finite(xi[d]) == 0 or is_finite(vi[d]) == 0 or ti.abs(xi[d]) > 1e30:
                bad = 1
        if bad == 1:
            sw.n_nonfinite[None] += 1
        else:
            ti.atomic_max(sw.max_speed[None], vi.norm())
